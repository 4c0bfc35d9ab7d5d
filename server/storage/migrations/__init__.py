"""Alembic environment and revisions of the store (``sinusim.server.storage.migrate`` runs them)."""
