"""Where a report came from: OLUC version, date, the commands, and SHA-256 of the model and input files."""

from __future__ import annotations

import datetime as dt
import hashlib
import html
import platform
from pathlib import Path
from typing import Sequence

from app import installed_version
from calib.io.inputfile import open_regular

_CHUNK = 1 << 20


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open_regular(path) as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _input_files(inputs: Sequence[Path]) -> list[Path]:
    files: list[Path] = []
    for p in inputs:
        if p.is_dir():
            files += sorted((p / "estimates").glob("*.csv")) + sorted((p / "baselines").glob("*.csv"))
            files += [p / n for n in ("truth.csv", "site.toml", "corrected.uwb.csv", "labels.uwb.csv")
                      if (p / n).exists()]
        else:
            files.append(p)
    return files


def provenance_html(inputs: Sequence[Path], *, models: Sequence[Path] = (), command: str | None = None,
                    commands: Sequence[str] = (), now: dt.datetime | None = None) -> str:
    """The provenance section: ``command`` made this report, ``commands`` (where given) made its inputs."""
    when = (now or dt.datetime.now(dt.timezone.utc)).strftime("%Y-%m-%d %H:%M:%S UTC")
    items = [("OLUC version", f"oluc {installed_version()} (Python {platform.python_version()})"),
             ("generated", when)]
    if command:
        items.append(("report command", command))
    if commands:
        items.append(("commands that made the inputs", "\n".join(commands)))
    if models:
        items.append(("model files (SHA-256)", "\n".join(f"{sha256_of(m)}  {m}" for m in models)))
    files = _input_files(inputs)
    items.append(("input files (SHA-256)", "\n".join(f"{sha256_of(f)}  {f}" for f in files)))
    body = "".join(f"<dt>{html.escape(k)}</dt><dd>{html.escape(v)}</dd>" for k, v in items)
    return f'<h2 id="provenance">Provenance</h2><dl class="provenance">{body}</dl>'
