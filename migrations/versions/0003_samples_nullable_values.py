"""samples: measured and computed values may be NULL (a faulted sensor's NaN)

A sensor fault's detecting cycle carries NaN in the readings (or in every input after a
failed DAQ read). SQLite stores NaN as NULL, which the NOT NULL columns of 0001 refused: the
recorder could not store that batch, and it is the evidence of the fault. Only the key and
the two clocks stay NOT NULL. On SQLite this is a batch migration (Alembic copies the table).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17 22:30:00

"""
from typing import Sequence, Union

from alembic import op
import sqlalchemy as sa


revision: str = '0003'
down_revision: Union[str, Sequence[str], None] = '0002'
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

VALUE_COLUMNS = (
    "setpoint_n", "target_n", "fx_n", "fy_n", "fz_raw_n", "force_n", "error_n", "u1_n",
    "u2_n", "u_n", "p_rodless_cmd_mpa", "p_rod_cmd_mpa", "v_rodless", "v_rod", "roll_rad",
    "pitch_rad", "yaw_rad", "path_x_mm", "path_y_mm", "path_z_mm", "progress", "lateness_s",
    "compute_s",
)


def _set_nullable(nullable: bool) -> None:
    with op.batch_alter_table("samples") as batch:
        for name in VALUE_COLUMNS:
            batch.alter_column(name, existing_type=sa.Double(), nullable=nullable)


def upgrade() -> None:
    _set_nullable(True)


def downgrade() -> None:
    # Rows holding NULL cannot go back under NOT NULL, and rewriting recorded values would
    # be a lie, so the downgrade refuses instead.
    bind = op.get_bind()
    cond = " OR ".join(f"{c} IS NULL" for c in VALUE_COLUMNS)
    n = bind.execute(sa.text(f"SELECT count(*) FROM samples WHERE {cond}")).scalar_one()
    if n:
        raise RuntimeError(
            f"cannot downgrade below 0003: {n} samples hold missing (NaN) values that the "
            "NOT NULL columns of 0002 cannot store"
        )
    _set_nullable(False)
