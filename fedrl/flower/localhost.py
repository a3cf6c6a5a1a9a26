"""A real Flower deployment on one machine: a SuperLink and one SuperNode per MG as
subprocesses on free localhost ports, the App bundle submitted with ``flwr run``.

This is what the deployment tests and ``benchmarks/bench_flower.py`` run, and a way to rehearse
a deployment before the MGs move to their own machines. It starts Flower's own executables
(``flower-superlink``, ``flower-supernode``, ``flwr``) from the running interpreter's folder;
``tls=True`` runs the SuperLink over TLS with SuperNode authentication
(:mod:`fedrl.flower.credentials`: a self-signed CA, a server certificate for localhost, one key
pair per SuperNode, each public key registered with ``flwr supernode register``).

Only the processes it started are ended, and those Flower spawned for them (a SuperExec, the
ServerApp, ClientApps: found by the deployment's own ports on their command lines).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

BIN = Path(sys.executable).parent
"""Where Flower's executables are (the running interpreter's environment)."""


def free_port() -> int:
    """A TCP port nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Wait until ``port`` accepts connections (``proc`` must stay alive meanwhile)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args[0]} exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on {port}")


def spawned(ports: Sequence[int]) -> list[int]:
    """The Flower processes spawned for a deployment (a SuperExec, the ServerApp, ClientApps,
    in sessions of their own): those whose command line names one of its ports."""
    marks = [f"127.0.0.1:{p}".encode() for p in ports]
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes()
        except OSError:
            continue
        if (b"flwr" in cmd or b"flower" in cmd) and any(m in cmd for m in marks):
            found.append(int(proc.name))
    return found


def descendants(pid: int) -> set[int]:
    """The processes below ``pid`` in the process tree (children, their children, ...)."""
    parent: dict[int, int] = {}
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                stat = (proc / "stat").read_text()
            except OSError:
                continue
            parent[int(proc.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p and c not in found]
        found.update(kids)
        todo.extend(kids)
    return found


def _kill(pids) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)


class LocalDeployment:
    """A SuperLink and SuperNodes on localhost, in ``root`` (logs in ``root/logs``, the
    SuperLink's database ``root/state.db``, ``flwr``'s configuration ``root/flwr-home``).

    ``app`` is the App bundle folder (copied to ``root/app``; ``clientapp`` replaces its
    ``clientapp`` component, e.g. the fault drills' ``fedrl.flower.faults:drill_client``).
    ``tls`` runs over TLS with SuperNode authentication. Use as a context manager: leaving it
    ends every process it started."""

    def __init__(self, root: str | Path, app: str | Path, *, tls: bool = False,
                 clientapp: str | None = None) -> None:
        self.root = Path(root).resolve()
        self.logs = self.root / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.tls = tls
        self.link = free_port()
        self.ports: dict[str, int] = {"superlink": self.link}
        self.procs: dict[str, subprocess.Popen] = {}
        self.node_ids: dict[str, int] = {}       # registered SuperNodes (TLS): name -> id
        self.exited: dict[str, int] = {}         # processes that ended on their own: code
        self.runs: list[int] = []                # the Flower runs submitted
        self._link_starts = 0
        self.home = self.root / "flwr-home"
        self.home.mkdir(exist_ok=True)
        self.certs = None
        if tls:
            from fedrl.flower.credentials import make_tls
            self.certs = make_tls(self.root / "certs", ("localhost", "127.0.0.1"))
        conn = (f'root-certificates = "{self.certs["ca"]}"\n' if tls else "insecure = true\n")
        (self.home / "config.toml").write_text(
            f'[superlink]\ndefault = "local"\n\n[superlink.local]\n'
            f'address = "127.0.0.1:{self.link}"\n{conn}')
        self.env = {**os.environ, "FLWR_TELEMETRY_ENABLED": "0", "FLWR_HOME": str(self.home),
                    "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
                    "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
        self.app = self.root / "app"
        shutil.copytree(Path(app), self.app, dirs_exist_ok=True)
        if clientapp is not None:
            toml = self.app / "pyproject.toml"
            lines = [f'clientapp = "{clientapp}"' if ln.startswith("clientapp =") else ln
                     for ln in toml.read_text().splitlines()]
            toml.write_text("\n".join(lines) + "\n")

    # ------------------------------------------------------------------ processes
    def _start(self, name: str, args: list[str], log: str | None = None) -> subprocess.Popen:
        out = open(self.logs / f"{log or name}.log", "a")  # noqa: SIM115 (the process's)
        p = subprocess.Popen([str(BIN / args[0]), *args[1:]], env=self.env, cwd=self.root,
                             stdout=out, stderr=subprocess.STDOUT)
        out.close()
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        """The log of a process of the deployment (``superlink``, an MG's name)."""
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def start_superlink(self) -> subprocess.Popen:
        """The SuperLink (again after :meth:`kill_superlink`: the same port and database)."""
        sec = ["--ssl-ca-certfile", str(self.certs["ca"]), "--ssl-certfile",
               str(self.certs["cert"]), "--ssl-keyfile", str(self.certs["key"]),
               "--enable-supernode-auth"] if self.tls else ["--insecure"]
        p = self._start("superlink", ["flower-superlink", *sec, "--host", "127.0.0.1",
                                      "--port", str(self.link),
                                      "--database", str(self.root / "state.db"),
                                      "--disable-runtime-dependency-installation"])
        wait_port(self.link, p)
        self._link_starts += 1
        return p

    def node_key(self, name: str, register: bool = True) -> Path:
        """A SuperNode's authentication key (TLS deployments), its public key registered
        with ``flwr supernode register`` unless ``register`` is False."""
        from fedrl.flower.credentials import make_node_key
        private, public = make_node_key(self.root / "keys", name)
        if register:
            res = self.flwr(["supernode", "register", str(public), "local", "--name", name,
                             "--format", "json"])
            if res.returncode != 0:
                raise RuntimeError(f"flwr supernode register failed:\n{res.stdout}"
                                   f"\n{res.stderr}")
            self.node_ids[name] = int(json.loads(res.stdout[res.stdout.index("{"):])
                                      ["node-id"])
        return private

    def start_supernode(self, name: str, node_config: Mapping[str, str], *,
                        key: Path | None = None) -> subprocess.Popen:
        """A SuperNode named ``name`` with ``node_config`` (``mg``, ``state-dir``, ...); over
        TLS it authenticates with ``key`` (default: a new key pair, registered)."""
        self.ports[name] = free_port()
        conf = " ".join(f"{k}='{v}'" for k, v in node_config.items())
        if self.tls:
            key = key if key is not None else self.node_key(name)
            sec = ["--root-certificates", str(self.certs["ca"]),
                   "--auth-supernode-private-key", str(key)]
        else:
            sec = ["--insecure"]
        return self._start(name, ["flower-supernode", *sec, "--superlink",
                                  f"127.0.0.1:{self.link}", "--host", "127.0.0.1",
                                  "--port", str(self.ports[name]), "--node-config", conf])

    def flwr(self, args: list[str], timeout: float = 120.0) -> subprocess.CompletedProcess:
        """The ``flwr`` CLI against this deployment's SuperLink."""
        return subprocess.run([str(BIN / "flwr"), *args], env=self.env, cwd=self.root,
                              capture_output=True, text=True, timeout=timeout)

    def submit(self, run_config: str) -> int:
        """``flwr run`` of the App bundle with ``run_config`` (``k=v`` pairs); the run id."""
        res = self.flwr(["run", str(self.app), "local", "--run-config", run_config,
                         "--format", "json"])
        if res.returncode != 0:
            raise RuntimeError(f"flwr run failed:\n{res.stdout}\n{res.stderr}")
        run_id = int(json.loads(res.stdout[res.stdout.index("{"):])["run-id"])
        self.runs.append(run_id)
        return run_id

    def server_log(self, run_id: int) -> str:
        """The ServerApp's log of a run (``flwr log RUN_ID --show``)."""
        res = self.flwr(["log", str(run_id), "local", "--show"])
        return res.stdout + res.stderr

    def finished(self) -> bool:
        """Whether the ServerApp of the SuperLink's current start has ended."""
        return "Finished task" in self.log("superlink").split("Starting Flower SuperLink")[-1]

    def kill(self, name: str) -> None:
        """SIGKILL one process of the deployment with what it spawned (the processes below it,
        and those naming its port that belong to no other process of the deployment): the
        machine of a SuperNode, or the SuperLink's with its SuperExec and ServerApp, dies."""
        p = self.procs.pop(name)
        others = {q.pid for q in self.procs.values()}
        for q in list(others):
            others |= descendants(q)
        victims = descendants(p.pid) | set(spawned([self.ports[name]]))
        p.kill()
        p.wait()
        _kill(victims - others)

    def kill_superlink(self) -> None:
        """SIGKILL the SuperLink with its SuperExec and ServerApp (the server's machine
        dies); the SuperNodes keep running."""
        self.kill("superlink")

    def stop(self) -> None:
        """End every process this deployment started, then what Flower spawned for it
        (those that had ended on their own are in :attr:`exited` with their exit code)."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                self.exited[name] = p.returncode
            p.terminate()
        for p in self.procs.values():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs.clear()
        _kill(spawned(list(self.ports.values())))

    def __enter__(self) -> LocalDeployment:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def tail(self, chars: int = 3000) -> str:
        """The end of every log, the ServerApp's of every run while the SuperLink runs (for a
        failure message)."""
        text = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-chars:]}"
                         for p in sorted(self.logs.glob("*.log")))
        link = self.procs.get("superlink")
        if link is not None and link.poll() is None:
            for run_id in self.runs:
                text += f"\n--- ServerApp of run {run_id}\n{self.server_log(run_id)[-chars:]}"
        return text
