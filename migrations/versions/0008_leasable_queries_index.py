"""queries: partial indexes over the leasable queries, in id order (a `next` no longer scans past
every query already labelled)

Revision ID: 0008
Revises: 0007
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

LEASABLE = "status IN ('ready', 'assigned')"


def upgrade() -> None:
    for name, columns in (("ix_queries_leasable_run_id", ["run_id", "id"]), ("ix_queries_leasable_id", ["id"])):
        op.create_index(name, "queries", columns, postgresql_where=sa.text(LEASABLE), sqlite_where=sa.text(LEASABLE))


def downgrade() -> None:
    op.drop_index("ix_queries_leasable_id", table_name="queries")
    op.drop_index("ix_queries_leasable_run_id", table_name="queries")
