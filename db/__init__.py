"""The radarlabel database: SQLAlchemy models, sessions, migrations and the shared queries.
Import point for callers: db.engine (open_db, session_scope, run_write), db.models, db.queries,
db.runs (model runs). Simulator truth is read only through db.eval_truth. Layer 4: imports
geometry, radar and store only.
"""
