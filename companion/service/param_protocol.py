"""The PARAM protocol of the component: list, read and set the ``CMP_*`` parameters.

Requests addressed to us (our system id or 0, our component id or 0) are answered with
PARAM_VALUE; a set that the table refuses is answered with the old value and a STATUSTEXT
saying why; an unknown name is not answered (the protocol says stay silent).  What a change
means for the running service is returned as an ``Effect`` for the loop to apply.
"""

from __future__ import annotations

from collections.abc import Callable

from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.records import record
from companion.service.params import Effect, ParamTable
from companion.service.publisher import Publisher

ParamRequest = mm.ParamRequestList | mm.ParamRequestRead | mm.ParamSet


@record
class Address:
    system_id: int
    component_id: int

    def addressed(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.system_id) and target_component in (0, self.component_id)


class ParamProtocol:
    def __init__(self, table: ParamTable, publisher: Publisher, address: Address) -> None:
        self.table = table
        self.publisher = publisher
        self.address = address
        self.requests_answered = 0

    def _send(self, index: int) -> None:
        t = self.table
        self.publisher.param_value(t.name(index), t.value(index), index, t.count)

    def answer(self, requests: list[ParamRequest], apply: Callable[[Effect], None], now_s: float) -> None:
        """Answer every request addressed to us; call `apply` with the effect of each accepted set.

        ``now_s`` (monotonic) drives the rate limits of ``ParamTable.admit_list`` / ``request``.
        """
        for req in requests:
            if not self.address.addressed(req.target_system, req.target_component):
                continue
            self.requests_answered += 1
            if isinstance(req, mm.ParamRequestList):
                for i in range(self.table.count if self.table.admit_list(now_s) else 0):  # rate limited
                    self._send(i)
            elif isinstance(req, mm.ParamRequestRead):
                index = req.index if req.index >= 0 else self.table.index_of(req.name)
                if index is not None and 0 <= index < self.table.count:
                    self._send(index)
            else:
                # Write policy (signed / gcs_system_ids), rate limit; an accepted change is announced.
                result = self.table.request(req, now_s)
                if result is None:
                    continue  # unknown name: the protocol says stay silent
                if result.message is not None:
                    self.publisher.statustext(dialect.MAV_SEVERITY_WARNING, f"CMP: {result.message}")
                if result.effect is not None:
                    apply(result.effect)
                self._send(result.index)
