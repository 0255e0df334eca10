"""The judgements before any write: the gate (``gate``: accept or refuse each compass, with
reasons in words) and the mount rotation check against IGRF's dip (``rotation``)."""
