"""The SITL peer's parameter server: PARAM_REQUEST_LIST / _READ / PARAM_SET with ranges."""

from __future__ import annotations

import logging
import math
from typing import Any

from firmware_bridge.flavors import INT32, Param
from firmware_bridge.link import MavLink

log = logging.getLogger(__name__)


class ParameterServer:
    """The flavor's parameter table, served as the autopilots do.

    Parameters
    ----------
    values : dict of str to Param
        Parameters in the order of their indices (the flavor's ``parameters()``).
    unanswered_every : int
        Leave one PARAM_REQUEST_READ in this many unanswered, starting with the first (PX4
        SITL was seen to); 0 answers all.
    hidden : frozenset of str
        Parameters the simulation uses but MAVLink does not show (an autopilot without them).
    """

    def __init__(
        self, values: dict[str, Param], unanswered_every: int, hidden: frozenset[str] = frozenset()
    ) -> None:
        self.values = values
        self.hidden = hidden
        self.unanswered_every = unanswered_every
        self.requests = 0
        self.refused = 0

    def __getitem__(self, name: str) -> float:
        return self.values[name].value

    def __contains__(self, name: object) -> bool:
        return name in self.values

    def _shown(self) -> list[str]:
        return [n for n in self.values if n not in self.hidden]

    def on_request_list(self, link: MavLink) -> None:
        for i, name in enumerate(self._shown()):
            self.send(link, name, i)

    def on_request_read(self, link: MavLink, msg: Any) -> None:
        self.requests += 1
        every = self.unanswered_every
        if every and self.requests % every == 1 % every:
            return  # as PX4 SITL did with one request in five: the client must retry
        names = self._shown()
        name = param_name(msg.param_id)
        index = int(msg.param_index)
        if 0 <= index < len(names):
            name = names[index]
        if name in names:
            self.send(link, name, names.index(name))

    def on_set(self, link: MavLink, msg: Any) -> None:
        name = param_name(msg.param_id)
        if name not in self.values or name in self.hidden:
            return
        p = self.values[name]
        value = float(msg.param_value)
        if p.ptype == INT32 and math.isfinite(value):
            value = float(round(value))
        if math.isfinite(value) and p.lo <= value <= p.hi:
            self.values[name] = p.with_value(value)
        else:
            # Refused: the reply carries the unchanged value, as the autopilots answer.
            self.refused += 1
            log.warning("PARAM_SET %s = %r refused (range %g..%g)", name, value, p.lo, p.hi)
        self.send(link, name, self._shown().index(name))

    def send(self, link: MavLink, name: str, index: int) -> None:
        p = self.values[name]
        link.mav.param_value_send(name.encode(), p.value, p.ptype, len(self._shown()), index)


def param_name(raw: Any) -> str:
    """A PARAM_* ``param_id`` as a string without its NUL padding."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).rstrip("\x00")
