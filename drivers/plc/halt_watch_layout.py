"""Constants shared by the HALT watch and its compiled poll loop (no numba import here)."""

from __future__ import annotations

_FC_READ_HOLDING = 3

# Kernel state words (int64 array shared with Python; written by the kernel, read after it returns).
_S_POLLS, _S_T_REQ, _S_T_REP, _S_T_PREV, _S_HALT, _S_LOST, _S_REASONS, _S_NEXT = 0, 1, 2, 3, 4, 5, 6, 7
_S_TID, _S_CMD, _S_STATUS, _S_MAX_GAP, _S_GAPS_10, _S_GAPS_25, _S_MAX_RTT, _S_RTTS_10 = 8, 9, 10, 11, 12, 13, 14, 15
_S_WORDS = 16
_RC_STOPPED, _RC_TRIP, _RC_LINK, _RC_PROTOCOL = 0, 1, -1, -2
_MSG_NOSIGNAL = 0x4000  # a closed peer is an error return, not SIGPIPE
_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
