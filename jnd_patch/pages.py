"""Results pages under ``docs/results/``: written by the script that measured them, never pasted.

Every page opens with the command that wrote it, the commit and the machine, and holds no
absolute path: paths under the repository are written relative to it, others by name only.
``write_page`` is the one way a benchmark or rollout script writes its ``--markdown PATH``.
"""

from __future__ import annotations

import os
import platform
import re
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "docs" / "results"


def commit() -> str:
    """The repository's commit (with ``+dirty`` if the tree has changes), or ``unknown`` outside git."""
    try:
        sha = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        if names:
            return names[0]
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> str:
    """CPU model, core count, memory, and the torch / transformers versions."""
    cpu = cpu_model()
    mem = ""
    try:
        pages, size = os.sysconf("SC_PHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
        mem = f", {pages * size / 2**30:.0f} GiB"
    except (ValueError, OSError, AttributeError):
        pass
    versions = []
    for name in ("torch", "transformers"):
        mod = sys.modules.get(name)
        if mod is not None:
            versions.append(f"{name} {mod.__version__}")
    return f"{cpu}, {os.cpu_count()} cores{mem}; python {platform.python_version()}" + (
        "; " + ", ".join(versions) if versions else "")


def relative(text: str) -> str:
    """``text`` with absolute paths removed: relative to the repository or the home directory, others by name."""
    text = text.replace(str(REPO) + os.sep, "")  # a sibling such as REPO-runs/ has no separator here
    text = re.sub(re.escape(str(REPO)) + r"(?![\w.+-])", ".", text)  # the repository itself, not REPO2
    home = str(Path.home())
    return re.sub(r"(?<![\w.:/~])/(?:[\w.+-]+/)+([\w.+-]+)", r"\1", text.replace(home + os.sep, ""))


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command that is running, as a user would type it from the repository root."""
    argv = list(sys.argv if argv is None else argv)
    head = argv[0] if argv else ""
    path = Path(os.path.abspath(head)) if head.endswith(".py") else None
    if path is not None and REPO / "jnd_patch" in path.parents:  # run with python -m jnd_patch....
        prog = "python -m " + ".".join(path.relative_to(REPO).with_suffix("").parts).removesuffix(".__main__")
    elif path is not None:
        prog = "python " + relative(str(path))
    else:
        prog = head
    return relative(" ".join([prog, *(shlex.quote(a) for a in argv[1:])]))


def header(title: str, command: str | None = None) -> str:
    """The top of a results page: title, command, commit, machine."""
    return (f"# {title}\n\n"
            f"- Written by: `{command or command_line()}`\n"
            f"- Commit: `{commit()}`\n"
            f"- Machine: {machine()}\n\n"
            "This page is written by the command above; do not edit it by hand, rerun the command.\n\n")


def write_page(path: str | os.PathLike, title: str, body: str, command: str | None = None) -> Path:
    """Write ``header + body`` to ``path`` (directories created); absolute paths in ``body`` are removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header(title, command) + relative(body).rstrip() + "\n")
    return path


def publish(text: str, markdown: str | os.PathLike | None, title: str) -> None:
    """Print ``text``; with ``markdown`` (a script's ``--markdown PATH``) also write it as a results page."""
    print(text)
    if markdown:
        print(f"page -> {write_page(markdown, title, text)}")


__all__ = ["RESULTS_DIR", "command_line", "commit", "header", "machine", "publish", "relative", "write_page"]
