"""segments: the true return (sum of true_rewards), so that run statistics are counted in SQL

Revision ID: 0005
Revises: 0004
"""

import json
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

CHUNK = 5000


def upgrade() -> None:
    with op.batch_alter_table("segments") as batch:
        batch.add_column(sa.Column("true_return", sa.Float(), nullable=True))
    # Existing segments: the sum of their stored rewards, read and written a chunk at a time.
    segments = sa.table(
        "segments", sa.column("id", sa.Integer), sa.column("true_rewards", sa.JSON), sa.column("true_return", sa.Float)
    )
    connection = op.get_bind()
    last = 0
    while True:
        rows = connection.execute(
            sa.select(segments.c.id, segments.c.true_rewards)
            .where(segments.c.id > last, segments.c.true_rewards.is_not(None))
            .order_by(segments.c.id)
            .limit(CHUNK)
        ).all()
        if not rows:
            break
        updates = []
        for row in rows:
            rewards = json.loads(row.true_rewards) if isinstance(row.true_rewards, str) else row.true_rewards
            if rewards is not None:  # a JSON null stored in the column
                updates.append({"segment_id": row.id, "value": float(sum(rewards))})
        if updates:
            connection.execute(
                segments.update()
                .where(segments.c.id == sa.bindparam("segment_id"))
                .values(true_return=sa.bindparam("value")),
                updates,
            )
        last = rows[-1].id


def downgrade() -> None:
    with op.batch_alter_table("segments") as batch:
        batch.drop_column("true_return")
