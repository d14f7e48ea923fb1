"""Where results go: run folders, JSON twins of printed tables, plain-text tables, progress."""

from __future__ import annotations

import datetime as dt
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from tqdm import tqdm

from shared.errors import NegdampError


def run_dir(out: str | None, kind: str) -> Path:
    """``out`` if given, else ``runs/<kind>-<UTC timestamp>``; created, or a clear error."""
    path = Path(out) if out else Path("runs") / f"{kind}-{dt.datetime.now(dt.UTC):%Y%m%d-%H%M%S}"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NegdampError(f"cannot create output folder {path}: {exc.strerror}") from None
    return path


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__} as JSON")


_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook)


def to_json(obj: Any) -> bytes:
    """Indented JSON of msgspec structs, dicts, lists and numpy scalars/arrays."""
    return msgspec.json.format(_ENCODER.encode(obj), indent=2) + b"\n"


def write_json(path: str | os.PathLike[str] | None, obj: Any) -> None:
    """Write ``obj`` (msgspec structs, dicts, lists) as indented JSON; no-op if ``path`` is None."""
    if path is None:
        return
    p = Path(path)
    try:
        if p.parent != Path():
            p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(to_json(obj))
    except OSError as exc:
        raise NegdampError(f"cannot write {p}: {exc.strerror}") from None


def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A plain aligned text table (numbers right-aligned)."""

    def fmt(v: object) -> str:
        if isinstance(v, float):
            return f"{v:.2f}" if abs(v) < 1000 else f"{v:.0f}"
        return "—" if v is None else str(v)

    cells = [[fmt(v) for v in r] for r in rows]
    widths = [max([len(h), *(len(r[i]) for r in cells)]) for i, h in enumerate(headers)]
    line = "  ".join(
        h.ljust(w) if i == 0 else h.rjust(w)
        for i, (h, w) in enumerate(zip(headers, widths, strict=True))
    )
    body = [
        "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in cells
    ]
    return "\n".join([line, "-" * len(line), *body])


def progress(total: int, desc: str) -> tqdm:
    """A progress bar on stderr (hidden when stderr is not a terminal)."""
    return tqdm(total=total, desc=desc, unit="run", file=sys.stderr, disable=None, leave=False)
