"""The HALT watch's poll loop compiled without the GIL (numba, nogil): see `drivers.plc.halt_watch`.

A module of its own so that importing the watch does not import numba; module level so that numba's disk cache
holds across processes (closures are recompiled every time). Linux: glibc's send/recv/clock_* by symbol. The
decorator is the vision kernels' (`cellctl.vision._jit.njit`: nogil, cached where numba finds a writable place,
else in the unit's state directory, else compiled in memory), so a read-only install does not break the import.
"""

from __future__ import annotations

from typing import Any

from numba import types

from cellctl.vision._jit import njit

from .halt_watch_layout import (
    _CLOCK_MONOTONIC,
    _FC_READ_HOLDING,
    _MSG_NOSIGNAL,
    _RC_LINK,
    _RC_PROTOCOL,
    _RC_STOPPED,
    _RC_TRIP,
    _S_CMD,
    _S_GAPS_10,
    _S_GAPS_25,
    _S_HALT,
    _S_LOST,
    _S_MAX_GAP,
    _S_MAX_RTT,
    _S_NEXT,
    _S_POLLS,
    _S_REASONS,
    _S_RTTS_10,
    _S_STATUS,
    _S_T_PREV,
    _S_T_REP,
    _S_T_REQ,
    _S_TID,
    _TIMER_ABSTIME,
)

clock_gettime: Any = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.voidptr))
clock_nanosleep: Any = types.ExternalFunction(
    "clock_nanosleep", types.int32(types.int32, types.int32, types.voidptr, types.voidptr)
)
c_send: Any = types.ExternalFunction("send", types.intp(types.int32, types.voidptr, types.uintp, types.int32))
c_recv: Any = types.ExternalFunction("recv", types.intp(types.int32, types.voidptr, types.uintp, types.int32))


@njit
def now_ns(ts: Any) -> int:
    clock_gettime(_CLOCK_MONOTONIC, ts.ctypes)
    return int(ts[0] * 1_000_000_000 + ts[1])


@njit
def recv_exact(fd: int, buf: Any, n: int, t0: int, timeout_ns: int, ts: Any) -> bool:
    got = 0
    while got < n:
        r = c_recv(fd, buf[got:].ctypes, n - got, 0)
        if r > 0:
            got += r
        elif r == 0:
            return False  # closed by the PLC
        elif now_ns(ts) - t0 > timeout_ns:
            return False  # SO_RCVTIMEO ran out (an early -1 is EINTR: try again)
    return True


@njit
def poll_until_trip(
    fd: int,
    req: Any,
    rep: Any,
    count: int,
    cmd_index: int,
    status_index: int,
    period_ns: int,
    timeout_ns: int,
    st: Any,
    stop: Any,
    ts: Any,
) -> int:
    while stop[0] == 0:
        tid = (st[_S_TID] + 1) & 0xFFFF
        st[_S_TID] = tid
        req[0] = tid >> 8
        req[1] = tid & 0xFF
        t_req = now_ns(ts)
        if c_send(fd, req.ctypes, 12, _MSG_NOSIGNAL) != 12:
            return _RC_LINK
        if not recv_exact(fd, rep, 7, t_req, timeout_ns, ts):
            return _RC_LINK
        length = (int(rep[4]) << 8) | int(rep[5])
        if length < 2 or length - 1 > rep.size - 7 or not recv_exact(fd, rep[7:], length - 1, t_req, timeout_ns, ts):
            return _RC_LINK if length >= 2 else _RC_PROTOCOL
        t_rep = now_ns(ts)
        if ((int(rep[0]) << 8) | int(rep[1])) != tid or rep[2] != 0 or rep[3] != 0:
            return _RC_PROTOCOL
        if rep[7] != _FC_READ_HOLDING or rep[8] != 2 * count or length - 3 < 2 * count:
            return _RC_PROTOCOL  # a Modbus exception or a short reply
        cmd = (int(rep[9 + 2 * cmd_index]) << 8) | int(rep[10 + 2 * cmd_index])
        status = (int(rep[9 + 2 * status_index]) << 8) | int(rep[10 + 2 * status_index])
        st[_S_POLLS] += 1
        if st[_S_T_REQ] > 0:
            gap = t_req - st[_S_T_REQ]
            st[_S_MAX_GAP] = max(st[_S_MAX_GAP], gap)
            st[_S_GAPS_10] += gap > 10_000_000
            st[_S_GAPS_25] += gap > 25_000_000
        st[_S_MAX_RTT] = max(st[_S_MAX_RTT], t_rep - t_req)
        st[_S_RTTS_10] += t_rep - t_req > 10_000_000
        st[_S_T_PREV] = st[_S_T_REQ]
        st[_S_T_REQ] = t_req
        st[_S_T_REP] = t_rep
        st[_S_CMD] = cmd
        st[_S_STATUS] = status
        halt = 1 if cmd & 8 else 0  # PlcCommand.HALT
        lost = 0 if status & 1 else 1  # PlcStatus.SAFETY_OK
        reasons = (1 if halt and not st[_S_HALT] else 0) | (2 if lost and not st[_S_LOST] else 0)
        st[_S_HALT] = halt
        st[_S_LOST] = lost
        nxt = st[_S_NEXT] + period_ns
        now = now_ns(ts)
        if nxt <= now:
            nxt = now  # overran: no burst to catch up
        st[_S_NEXT] = nxt
        if reasons:
            st[_S_REASONS] = reasons
            return _RC_TRIP
        ts[0] = nxt // 1_000_000_000
        ts[1] = nxt % 1_000_000_000
        clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ts.ctypes, ts.ctypes)
    return _RC_STOPPED
