"""Alembic environment: run on the connection that ``migrate.upgrade_to_head`` hands in.

The server migrates itself at start (never from the command line), so
there is no alembic.ini and no logging set-up here; ``alembic`` on the
command line still works with ``-x url=...`` for making new revisions.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine

from sinusim.server.storage.tables import metadata

config = context.config
connection = config.attributes.get("connection")
if connection is None:  # the alembic command line, e.g. `alembic revision --autogenerate -x url=sqlite:///x.db`
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option("sqlalchemy.url")
    with create_engine(url).begin() as conn:
        context.configure(connection=conn, target_metadata=metadata, render_as_batch=True)
        with context.begin_transaction():
            context.run_migrations()
else:
    # render_as_batch: SQLite alters a table by copying it, which batch mode does for it.
    context.configure(connection=connection, target_metadata=metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()
