"""Alembic migrations of the radarlabel schema, shipped inside the package (no alembic.ini needed).

Run them with `radarlabel db upgrade --db URL` or db.engine.upgrade(engine). Revisions are named
0001, 0002, ...; each one freezes its own table definitions and never imports db.models.
"""
