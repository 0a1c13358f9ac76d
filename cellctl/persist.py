"""What survives a restart, in the state directory, written atomically.

`state.json` holds the pallet id, the groups delivered on it and the last cycle time; `csm_samples.npz` the
latest CSM samples. Each write goes to a temporary file in the same directory, is fsynced, renamed over the old
file and the directory is fsynced, so a power loss leaves either the old or the new file, never half of one.
"""

from __future__ import annotations

import json
import os
import tempfile
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.faults import StateFileCorrupt

STATE_FILE = "state.json"
SAMPLES_FILE = "csm_samples.npz"
FORMAT = 1


@dataclass(frozen=True)
class CellMemory:
    """The persisted part of the cell's state."""

    pallet_id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    groups_delivered: int = 0
    last_cycle_ms: int = 0
    cycles_total: int = 0

    def delivered(self, cycle_ms: int) -> CellMemory:
        """After one group was handed to the outfeed."""
        return replace(
            self,
            groups_delivered=self.groups_delivered + 1,
            last_cycle_ms=cycle_ms,
            cycles_total=self.cycles_total + 1,
        )

    def new_pallet(self) -> CellMemory:
        """After the PLC reported a new pallet."""
        return replace(self, pallet_id=uuid.uuid4().hex[:12], groups_delivered=0)


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


class StateStore:
    """Reads and writes `CellMemory` and CSM samples in one directory."""

    def __init__(self, state_dir: Path) -> None:
        self.dir = Path(state_dir)

    def load(self) -> CellMemory:
        """The persisted memory, or a fresh one when there is none.

        Raises:
            StateFileCorrupt: the file exists but cannot be read; it is left in place for inspection.
        """
        path = self.dir / STATE_FILE
        if not path.exists():
            return CellMemory()
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            if raw.get("format") != FORMAT:
                raise ValueError(f"format {raw.get('format')!r}, expected {FORMAT}")
            fields = {k: raw[k] for k in ("pallet_id", "groups_delivered", "last_cycle_ms", "cycles_total")}
            mem = CellMemory(**fields)
            if not isinstance(mem.groups_delivered, int) or mem.groups_delivered < 0:
                raise ValueError(f"groups_delivered {mem.groups_delivered!r}")
            return mem
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise StateFileCorrupt(f"{path}: {exc}", path=str(path)) from None

    def save(self, mem: CellMemory) -> None:
        """Write the memory atomically."""
        payload: dict[str, Any] = {"format": FORMAT, **asdict(mem)}
        _atomic_write(self.dir / STATE_FILE, json.dumps(payload, indent=1).encode())

    def save_samples(self, samples: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        """Write CSM samples `{camera_id: (xyz (N,3), xy (N,2))}` atomically."""
        import io

        arrays: dict[str, np.ndarray] = {}
        for cam, (xyz, xy) in samples.items():
            arrays[f"{cam}.xyz"] = np.asarray(xyz, dtype=float)
            arrays[f"{cam}.xy"] = np.asarray(xy, dtype=float)
        buf = io.BytesIO()
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        _atomic_write(self.dir / SAMPLES_FILE, buf.getvalue())

    def load_samples(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The persisted CSM samples (empty when none).

        Raises:
            StateFileCorrupt: the file cannot be read.
        """
        path = self.dir / SAMPLES_FILE
        if not path.exists():
            return {}
        try:
            with np.load(path) as data:
                cams = sorted({k.rsplit(".", 1)[0] for k in data.files})
                return {c: (data[f"{c}.xyz"], data[f"{c}.xy"]) for c in cams}
        except (OSError, ValueError, KeyError) as exc:
            raise StateFileCorrupt(f"{path}: {exc}", path=str(path)) from None
