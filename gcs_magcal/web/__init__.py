"""The live page for the person holding the vehicle (``--web``), and the spoken coach (``--speak``).

:mod:`.bind` where it listens and its token, :mod:`.document` the status as the page's JSON,
:mod:`.speech` the spoken phrases and their pacing, :mod:`.server` the aiohttp server,
:mod:`.view` the page as a view of the session's status, :mod:`.speaker` the local speech
engine; the page itself (HTML, JS, CSS) is in ``assets/``. Importing this package imports no
server library: the command line's ``--help`` stays fast.
"""
