"""runs: labelling instructions (Markdown) and their version; labels: the version each was given under

Revision ID: 0009
Revises: 0008
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("instructions", sa.Text(), nullable=True))
        batch.add_column(sa.Column("instructions_version", sa.Integer(), server_default="0", nullable=False))
    with op.batch_alter_table("labels") as batch:
        batch.add_column(sa.Column("instructions_version", sa.Integer(), server_default="0", nullable=False))


def downgrade() -> None:
    with op.batch_alter_table("labels") as batch:
        batch.drop_column("instructions_version")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("instructions_version")
        batch.drop_column("instructions")
