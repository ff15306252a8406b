"""instructions_versions: the text of each version of a run's labelling instructions, so that the
version a label records can be read back after an edit

Revision ID: 0010
Revises: 0009

Until this revision only the current text was kept. Upgrading keeps each run's current text as
its current version; the texts of versions edited away before it are gone, and so is when the
current one was given, unless it is the version the run was made with.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "instructions_versions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("text", sa.Text(), nullable=False),
        sa.Column("author_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(
            ["run_id"], ["runs.id"], name=op.f("fk_instructions_versions_run_id_runs"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["author_id"],
            ["annotators.id"],
            name=op.f("fk_instructions_versions_author_id_annotators"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_instructions_versions")),
        sa.UniqueConstraint("run_id", "version", name="uq_instructions_versions_run_version"),
    )
    op.execute(
        "INSERT INTO instructions_versions (run_id, version, text, author_id, created_at) "
        "SELECT id, instructions_version, instructions, NULL, "
        "CASE WHEN instructions_version = 1 THEN created_at ELSE NULL END "
        "FROM runs WHERE instructions IS NOT NULL"
    )


def downgrade() -> None:
    op.drop_table("instructions_versions")
