"""Long commands show progress on a terminal, and stay quiet in a pipe or with --json."""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
QUICK = ["--set", "trajectory.edge_mm=5", "--set", "compensation.identify=false"]


def _run(stderr_tty: bool, *extra: str) -> tuple[str, str]:
    cmd = [sys.executable, "-m", "service.cli", "run", "scenarios/paper_closed_0g.toml"]
    cmd += [*QUICK, *extra]
    if not stderr_tty:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
        return p.stdout, p.stderr
    master, slave = pty.openpty()
    # A terminal of 120 columns (a fresh pty has none, and a bar needs a width).
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # the child closed its end
            break
        if not data:
            break
        chunks.append(data)
    out, _ = proc.communicate(timeout=120)
    os.close(master)
    return out, b"".join(chunks).decode(errors="replace")


def test_run_shows_a_bar_on_a_terminal_only() -> None:
    _, err = _run(True)
    assert "contiq run" in err and "%" in err  # tqdm's bar, on the terminal
    out, err = _run(False, "--json")
    assert "%|" not in err and out.lstrip().startswith("{")
