"""Walk README.md top to bottom: run every command of its ``sh`` blocks on the simulator and
report each one's outcome (``make readme-check``).

Usage: .venv/bin/python bench/readme_check.py [--full] [--out DIR]

Each command runs as written, from the repository root, with three kinds of exception,
each printed with its reason:

- ``make test`` is what CI runs (and what would run this script): not repeated here;
  ``make demo`` runs only with ``--full`` (it is ``contiq paper --out out/paper``, which
  runs anyway);
- the long experiments run on a quick copy unless ``--full``: the sweep and the Optuna
  search on a 10 mm cube without the motion calibration, one seed, four trials (the same
  commands, the same files otherwise);
- what needs a display or a cluster is checked as far as it can be here: the Rerun viewer
  (the recording is read back instead), ``contiq watch`` (to a recording file instead of a
  viewer), the Dask cluster (a local one on loopback, if ``dask`` starts one).

The service block runs for real: ``contiq serve`` on a free port with the README's
``CONTIQ_TOKEN``, then its two ``curl`` commands (``enable``, a cube ``move_cp``), then
``contiq watch``, then SIGTERM. Exit 0 when every command did what the README says.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import shlex
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
QUICK_SET = ["trajectory.edge_mm=10.0", "compensation.identify=false"]


def sh_commands(readme: str) -> list[str]:
    """The commands of the README's ``sh`` blocks, continuation lines joined, comments and
    output lines (``# ...``) dropped."""
    out: list[str] = []
    for block in re.findall(r"```sh\n(.*?)```", readme, re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            cmd = re.sub(r"\s+#.*$", "", line).strip()
            if cmd and not cmd.startswith("#"):
                out.append(cmd)
    return out


class Walk:
    def __init__(self, full: bool, out: Path) -> None:
        self.full = full
        self.out = out
        self.results: list[tuple[str, str, str]] = []
        self.env = dict(os.environ)
        self.quick_dir = out / "quick"
        self.quick_dir.mkdir(parents=True, exist_ok=True)

    def record(self, cmd: str, outcome: str, detail: str = "") -> None:
        self.results.append((cmd, outcome, detail))
        print(f"[{outcome}] {cmd}" + (f"  -- {detail}" if detail else ""), flush=True)

    def run(self, cmd: str, timeout_s: float = 900.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            cmd,
            shell=True,
            cwd=ROOT,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            executable="/bin/bash",
        )

    def check(self, cmd: str, ok_codes: tuple[int, ...] = (0,), note: str = "") -> bool:
        p = self.run(cmd)
        ok = p.returncode in ok_codes
        tail = (p.stderr or p.stdout).strip().splitlines()[-1:] if not ok else []
        self.record(cmd, "ok" if ok else "FAILED", note or (tail[0] if tail else ""))
        return ok

    # --- the quick copies of the experiment files ------------------------------------------

    def quick_sweep(self, path: str) -> str:
        src = ROOT / path
        text = src.read_text(encoding="utf-8")
        data = tomllib.loads(text)
        base = (src.parent / data["base"]).resolve()
        lines = [
            line for line in text.splitlines() if not re.match(r"\s*(base|repeats|set)\s*=", line)
        ]
        head = [
            f'base = "{base}"',
            "repeats = 1",
            "set = [" + ", ".join(json.dumps(s) for s in QUICK_SET) + "]",
        ]
        # The top-level keys go before the first table.
        first_table = next(i for i, line in enumerate(lines) if line.startswith("["))
        lines[first_table:first_table] = [*head, ""]
        dst = self.quick_dir / src.name
        dst.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return str(dst)

    def fresh_results(self, sweep_file: str) -> None:
        """A sweep's results folder left by an earlier walk is removed (a marker file says
        so); one without the marker holds somebody's results and is left alone."""
        name = tomllib.loads((ROOT / sweep_file).read_text(encoding="utf-8"))["name"]
        folder = ROOT / "out" / "sweeps" / name
        if (folder / ".readme-check").exists():
            shutil.rmtree(folder)

    def mark_results(self, sweep_file: str) -> None:
        name = tomllib.loads((ROOT / sweep_file).read_text(encoding="utf-8"))["name"]
        folder = ROOT / "out" / "sweeps" / name
        if folder.is_dir():
            (folder / ".readme-check").write_text("written by bench/readme_check.py\n")

    def experiment(self, cmd: str) -> None:
        words = shlex.split(cmd)
        files = [w for w in words if w.startswith("scenarios/sweeps/") and w.endswith(".toml")]
        if " sweep " in cmd and "--resume" not in words:
            for f in files:
                self.fresh_results(f)
        if self.full:
            self.check(cmd)
            for f in files:
                self.mark_results(f)
            return
        new = []
        for w in words:
            if w.startswith("scenarios/sweeps/") and w.endswith(".toml"):
                w = self.quick_sweep(w)
            new.append(w)
        if "tune" in words:
            i = new.index("--trials")
            new[i + 1] = "4"
        self.check(
            shlex.join(new),
            note="quick copy: 10 mm cube, one seed" + (", 4 trials" if "tune" in words else ""),
        )
        for f in files:
            self.mark_results(f)

    # --- the blocks that need more than running a command ------------------------------------

    def serve_block(self, cmds: list[str]) -> None:
        token = secrets.token_urlsafe(24)
        self.env["CONTIQ_TOKEN"] = token
        self.record(cmds[0], "ok", "CONTIQ_TOKEN set for the rest of the walk")
        port_file = self.out / "serve-port.json"
        port_file.unlink(missing_ok=True)
        server = subprocess.Popen(
            [str(ROOT / ".venv/bin/contiq"), "serve", "--port", "0", "--port-file", str(port_file)],
            cwd=ROOT,
            env=self.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            deadline = time.monotonic() + 60.0
            while not port_file.exists() and server.poll() is None:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.1)
            if not port_file.exists():
                self.record(cmds[1], "FAILED", "the service did not start")
                return
            port = json.loads(port_file.read_text())["port"]
            self.record(cmds[1], "ok", f"listening (port {port} instead of 8765)")
            for cmd in cmds[2:4]:
                real = cmd.replace("127.0.0.1:8765", f"127.0.0.1:{port}")
                p = self.run(real + " -w '\\n%{http_code}'", timeout_s=30.0)
                code = p.stdout.strip().splitlines()[-1] if p.stdout.strip() else "?"
                ok = p.returncode == 0 and code in ("200", "202")
                self.record(cmd, "ok" if ok else "FAILED", f"HTTP {code}")
            watch = cmds[4].replace("127.0.0.1:8765", f"127.0.0.1:{port}")
            rrd = self.out / "watch.rrd"
            self.check(
                f"{watch} --rrd {rrd} --seconds 3",
                note="to a recording file (no display here); then the file is checked",
            )
            if not (rrd.is_file() and rrd.stat().st_size > 0):
                self.record(cmds[4], "FAILED", "no recording written")
        finally:
            server.send_signal(signal.SIGTERM)
            try:
                rc = server.wait(timeout=30)
            except subprocess.TimeoutExpired:
                server.kill()
                rc = -9
            self.record("(SIGTERM to contiq serve)", "ok" if rc == 0 else "FAILED", f"exit {rc}")

    def viewer(self, cmd: str) -> None:
        rrd = cmd.split()[-1]
        code = (
            "import sys; from rerun.chunk import RrdReader; "
            "print(sum(c.num_rows for c in RrdReader(sys.argv[1]).stream()))"
        )
        p = self.run(f"{ROOT}/.venv/bin/python -c {shlex.quote(code)} {rrd}", timeout_s=120.0)
        ok = p.returncode == 0 and p.stdout.strip().isdigit() and int(p.stdout.strip()) > 0
        self.record(cmd, "ok" if ok else "FAILED", "no display here: the recording was read back")

    # --- the walk ------------------------------------------------------------------------------

    def walk(self, cmds: list[str]) -> int:
        i = 0
        while i < len(cmds):
            cmd = cmds[i]
            if cmd == "make test":
                self.record(cmd, "skipped", "what CI runs (and what would run this walk)")
            elif cmd == "make demo":
                if self.full:
                    self.check(cmd)
                else:
                    self.record(cmd, "skipped", "contiq paper --out out/paper runs below")
            elif cmd.startswith("export CONTIQ_TOKEN"):
                self.serve_block(cmds[i : i + 5])
                i += 5
                continue
            elif cmd.startswith(".venv/bin/rerun "):
                self.viewer(cmd)
            elif re.search(r"\b(SWEEP|HOST)\b", cmd):
                self.record(cmd, "skipped", "SWEEP and HOST are placeholders")
            elif " sweep " in cmd or " tune " in cmd:
                if "--dry-run" in cmd:
                    self.check(cmd)
                else:
                    self.experiment(cmd)
            elif cmd.endswith("best.toml") and not self.full:
                self.check(
                    cmd + " " + " ".join(f"--set {s}" for s in QUICK_SET),
                    note="the quick sweep's winner, on the quick cube",
                )
            elif " report " in cmd:
                self.check(cmd)
            else:
                self.check(cmd)
            i += 1
        failed = [r for r in self.results if r[1] == "FAILED"]
        print(f"\nREADME walk: {len(self.results)} steps, {len(failed)} failed")
        return 1 if failed else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--full", action="store_true", help="the long experiments as written")
    ap.add_argument("--out", default="out/readme-check", help="scratch folder")
    args = ap.parse_args()
    cmds = sh_commands((ROOT / "README.md").read_text(encoding="utf-8"))
    return Walk(args.full, ROOT / args.out).walk(cmds)


if __name__ == "__main__":
    sys.exit(main())
