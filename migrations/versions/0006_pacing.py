"""pacing: where the trainer is, when each batch's pairs were selected, each label's age, and
queries withdrawn by a later batch

Revision ID: 0006
Revises: 0005
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

STATUSES = "status IN ('pending', 'ready', 'assigned', 'labeled', 'expired', 'withdrawn')"
OLD_STATUSES = "status IN ('pending', 'ready', 'assigned', 'labeled', 'expired')"


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("progress_step", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("progress_updates", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("progress_at", sa.DateTime(), nullable=True))
    with op.batch_alter_table("batches") as batch:
        batch.add_column(sa.Column("step", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("updates", sa.Integer(), nullable=True))
    with op.batch_alter_table("labels") as batch:
        batch.add_column(sa.Column("age_steps", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("age_updates", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("age_s", sa.Float(), nullable=True))
    with op.batch_alter_table("queries") as batch:
        batch.add_column(sa.Column("withdrawn_by", sa.Integer(), nullable=True))
        batch.create_foreign_key(
            op.f("fk_queries_withdrawn_by_batches"), "batches", ["withdrawn_by"], ["id"], ondelete="SET NULL"
        )
        batch.create_index(op.f("ix_queries_withdrawn_by"), ["withdrawn_by"], unique=False)
        batch.drop_constraint(op.f("ck_queries_status"), type_="check")
        batch.create_check_constraint(op.f("ck_queries_status"), STATUSES)


def downgrade() -> None:
    # the schema before knew no withdrawn query: such a query is one that was never answered
    op.execute("UPDATE queries SET status = 'expired' WHERE status = 'withdrawn'")
    with op.batch_alter_table("queries") as batch:
        batch.drop_constraint(op.f("ck_queries_status"), type_="check")
        batch.create_check_constraint(op.f("ck_queries_status"), OLD_STATUSES)
        batch.drop_index(op.f("ix_queries_withdrawn_by"))
        batch.drop_constraint(op.f("fk_queries_withdrawn_by_batches"), type_="foreignkey")
        batch.drop_column("withdrawn_by")
    with op.batch_alter_table("labels") as batch:
        batch.drop_column("age_s")
        batch.drop_column("age_updates")
        batch.drop_column("age_steps")
    with op.batch_alter_table("batches") as batch:
        batch.drop_column("updates")
        batch.drop_column("step")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("progress_at")
        batch.drop_column("progress_updates")
        batch.drop_column("progress_step")
