"""Safe parameter upload: plan, backup, verified write with rollback, verify, export.

``plan`` (pure) turns calibrations into the exact parameter writes; ``armed`` refuses every
write while the vehicle's HEARTBEAT says armed; ``backup`` keeps the values
they replace in a Mission Planner ``.param`` file; ``writer`` writes over a link with echo
confirmation, back-off and rollback, journalling progress so an interrupted write is detected
on the next run; ``verify`` reads back and checks the corrected field; ``export`` writes
``.param`` / QGroundControl ``.params`` files.
"""
