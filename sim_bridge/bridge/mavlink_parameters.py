"""PX4's mavlink_parameters: the PARAM protocol (list, read by name or index, set with PX4's type
rules).
"""

from __future__ import annotations

from ..params import (
    MAV_PARAM_TYPE_INT32,
    ParamError,
    decode_wire,
    encode_wire,
)
from .px4_defs import M


class MavlinkParameters:
    """PX4's mavlink_parameters."""

    # Parameters --------------------------------------------------------------------------------
    def _param_value(self, index: int):
        d, v = self.params.entry(index)
        return M.MAVLink_param_value_message(d.name.encode(), encode_wire(v, d.type), d.type,
                                             len(self.params), index)

    def _on_param_request_list(self, link, msg):
        if self._targets_us(msg):
            for i in range(len(self.params)):
                self.emit(link, self._param_value(i))
        return None

    def _on_param_request_read(self, link, msg):
        if not self._targets_us(msg):
            return None
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                self.emit(link, self._param_value(msg.param_index))
            return None
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        i = self.params.index(name)
        if i is not None:     # unknown names get no answer, as PX4
            self.emit(link, self._param_value(i))
        return None

    def _on_param_set(self, link, msg):
        if not self._targets_us(msg):
            return None
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        i = self.params.index(name)
        if i is None:
            self.counters.params_refused += 1
            self.statustext(f"[pm] unknown param: {name}", M.MAV_SEVERITY_WARNING)
            return None
        d = self.params.defs[i]
        if msg.param_type != d.type:
            # PX4 v1.15 drops a PARAM_SET whose type is not the parameter's: no PARAM_VALUE
            # (measured, tests/test_px4_differential.py); the bridge also says why
            self.counters.params_refused += 1
            self.statustext(f"[pm] {name} is {'INT32' if d.type == MAV_PARAM_TYPE_INT32 else 'REAL32'}, "
                            f"got type {msg.param_type}", M.MAV_SEVERITY_WARNING)
            return None
        try:
            value = decode_wire(msg.param_value, msg.param_type)
            self.params.set(name, value, msg.param_type)
            self.counters.params_set += 1
        except ParamError as exc:
            self.counters.params_refused += 1
            self.statustext(f"[pm] {exc}", M.MAV_SEVERITY_WARNING)
            self.emit(link, self._param_value(i))   # the unchanged value says "not set"
            return None
        self.emit(None, self._param_value(i))       # PX4 announces a change on every link
        return None
