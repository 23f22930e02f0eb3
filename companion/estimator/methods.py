"""The estimation methods: the only list of them.

The config (``filter.method``), the command line (``--method``), the wire (GYRO_DRIFT_ESTIMATE
``method``, the ``CMP_METHOD`` parameter) and the simulator's scores all derive from this enum.
A member is its config name (a ``str``: ``Method.EKF == "ekf"``, and JSON prints the name); its
wire code is ``code``, the position in this list.  Adding a method means one member here and one
module that implements ``companion.estimator.base.Estimator``, registered in ``registry``.
"""

from __future__ import annotations

import enum


class Method(enum.StrEnum):
    EKF = "ekf"  # the project's filter: quadratic model, no square roots (docs/design.md §4)
    PAPER = "paper"  # the seed's filter, made consistent
    OFF = "off"  # raw gyro, no compensation

    @property
    def code(self) -> int:
        """Wire code (GYRO_DRIFT_ESTIMATE.method, CMP_METHOD): 0 ekf, 1 paper, 2 off."""
        return list(Method).index(self)

    @classmethod
    def parse(cls, name: object) -> Method:
        """The method called `name`; ValueError naming the choices otherwise."""
        try:
            return cls(str(name))
        except ValueError:
            raise ValueError(f"must be one of {', '.join(labels())}, got {name!r}") from None

    @classmethod
    def from_code(cls, code: int) -> Method:
        """The method with wire code `code`; ValueError otherwise."""
        members = list(cls)
        if not 0 <= int(code) < len(members):
            raise ValueError(f"method code must be one of {list(range(len(members)))}, got {code}")
        return members[int(code)]


def labels() -> tuple[str, ...]:
    """Every method's name, in wire-code order."""
    return tuple(m.value for m in Method)
