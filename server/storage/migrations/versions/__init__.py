"""The revisions, oldest first; each names its ``down_revision``. Add one per schema change."""
