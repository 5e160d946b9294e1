"""The role ladder: ``viewer`` < ``operator`` < ``engineer`` < ``admin``.

Each role may do everything the roles below it may:

- viewer: read everything except the audit trail and the user/token lists;
- operator: run the cell (enable/retract/reset, setpoints within the limits, start, hold,
  resume and stop runs, acknowledge alarms);
- engineer: also edit recipes, controller gains, calibration/configuration (and fault
  injection), and read the audit trail;
- admin: also manage users and API tokens.

E-STOP is the exception: any authenticated caller, whatever the role (server.auth.deps).
"""

from __future__ import annotations

from enum import IntEnum


class Role(IntEnum):
    viewer = 1
    operator = 2
    engineer = 3
    admin = 4

    def __str__(self) -> str:
        return self.name

    @classmethod
    def parse(cls, value: str | Role) -> Role:
        """``Role`` from its name; ``ValueError`` naming the known roles otherwise."""
        if isinstance(value, Role):
            return value
        try:
            return cls[str(value).strip().lower()]
        except KeyError:
            raise ValueError(f"unknown role {value!r}; known: {', '.join(ROLE_NAMES)}") from None


ROLE_NAMES: tuple[str, ...] = tuple(r.name for r in Role)
