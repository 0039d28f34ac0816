"""Write the lock file from an environment: ``python scripts/write_lock.py PYTHON requirements.lock``.

Every installed distribution but the project itself, with its exact version (``pip freeze``), torch's local
build tag dropped (``torch==2.13.0`` is the CPU build the Makefile installs first; the tag would not match the
same wheel's name elsewhere), sorted, under a header saying which Python and platform it was resolved on.
"""

from __future__ import annotations

import platform
import re
import subprocess
import sys
from pathlib import Path


def lock_lines(python: str) -> list[str]:
    out = subprocess.run([python, "-m", "pip", "freeze", "--exclude-editable"], capture_output=True, text=True,
                         check=True).stdout
    lines = []
    for line in out.splitlines():
        line = line.strip()
        if not line or line.startswith("#") or line.lower().startswith("shieldpis"):
            continue
        if " @ " in line:
            raise SystemExit(f"write_lock: {line!r} is not from a registry; install it from one first")
        lines.append(re.sub(r"^(torch==[^+]+)\+\w+$", r"\1", line))
    return sorted(lines, key=str.lower)


def main(argv: list[str]) -> int:
    if len(argv) not in (2, 3):
        sys.stderr.write("usage: python scripts/write_lock.py PYTHON LOCKFILE [EXTRAS]\n")
        return 2
    python, path = argv[:2]
    extras = argv[2] if len(argv) == 3 else ""
    version = subprocess.run([python, "-c", "import sys; print(sys.version.split()[0])"], capture_output=True,
                             text=True, check=True).stdout.strip()
    header = [f"# The exact versions `make demo` and `make test` install (resolved on Python {version}, "
              f"{platform.system()} {platform.machine()}).",
              "# Regenerate with `make lock`; `make test-latest` runs the suite without it."]
    if extras:
        header.append(f"# The project with its extras [{extras}].")
    Path(path).write_text("\n".join(header + lock_lines(python)) + "\n")
    print(f"write_lock: {path}: {len(lock_lines(python))} packages")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
