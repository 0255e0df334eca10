"""Coaching the pilot: which orientations were seen (``coverage``), which the gate needs
(``coverage_need``: the one rule the coach and the gate share), what to do next on a tumble or a
heavy vehicle (``tumble``) and in flight (``flight``)."""
