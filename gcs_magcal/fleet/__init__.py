"""Fleet compass health: every log of every vehicle, analysed in parallel (Dask), kept (DuckDB).

One module per job: :mod:`discover` (find logs, content hashes), :mod:`analysis` (one log →
its rows, a pure function), :mod:`ingest` (the Dask driver, one writer), :mod:`store` (the
DuckDB schema and transactional writes), :mod:`history` (flights, change detection, verdicts),
:mod:`report` (terminal table, JSON, self-contained HTML).
"""
