"""Run the ``hnf`` command in a child process forked from a warm server, under an address-space limit.

A fresh ``python -m hnf_cli`` spends about 3 s importing torch before it reads a byte of the file
under test; the crafted-file suites run a few hundred such children. Here one server process per
test process imports torch and hnf once (multiprocessing's ``forkserver``: a process started
fresh and single-threaded, so forking it is safe, unlike forking pytest's threaded workers), and
every case is a fork of it: a process of its own, with its own address-space limit, working
folder, environment, exit code and standard streams, killed when it outlives its timeout, as a
fresh child would be. What it does not redo is the import.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import os
import resource
import secrets
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

# what the server imports once, so that no child pays for it
PRELOAD = ["torch", "numpy", "h5py", "trimesh", "hnf_cli.cli", "hnf_cli.jobs.query", "hnf_cli.interop.sources"]


def _virtual_size() -> int:
    """This process's mapped address space in bytes (VmSize)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize in /proc/self/status")


def _child(entry: str, args: list[str], cwd: str, env: dict[str, str], address_limit: int, out: str,
           err: str) -> None:
    """The forked child: streams to files, the case's folder and environment, the limit, then ``entry(args)``."""
    for fd, path in ((1, out), (2, err)):
        opened = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(opened, fd)
        os.close(opened)
    sys.stdout = open(1, "w", closefd=False)  # noqa: SIM115 - the process ends with its streams
    sys.stderr = open(2, "w", closefd=False)  # noqa: SIM115
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    if address_limit:
        if _virtual_size() > address_limit // 2:
            print(f"forked_cli: the server already maps {_virtual_size()} bytes, half the limit", file=sys.stderr)
            sys.stderr.flush()
            os._exit(99)
        resource.setrlimit(resource.RLIMIT_AS, (address_limit, address_limit))
    sys.argv = ["hnf", *args]
    code: object = 1
    try:
        import importlib

        module, function = entry.split(":")
        code = getattr(importlib.import_module(module), function)(args)
    except SystemExit as exc:
        code = exc.code
    except BaseException:  # as the interpreter would: a traceback on stderr, exit 1
        import traceback

        traceback.print_exc()
        code = 1
    if not isinstance(code, int):
        if code is not None:
            print(code, file=sys.stderr)
        code = 0 if code is None else 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


_CONTEXT: multiprocessing.context.BaseContext | None = None


def _context() -> multiprocessing.context.BaseContext:
    global _CONTEXT
    if _CONTEXT is None:
        _CONTEXT = multiprocessing.get_context("forkserver")
        _CONTEXT.set_forkserver_preload(PRELOAD)
    return _CONTEXT


def run_hnf(args: list[str], cwd: Path, env: dict[str, str], address_limit: int | None, timeout: float,
            entry: str = "hnf_cli.cli:main") -> subprocess.CompletedProcess:
    """``hnf ARGS`` in a forked child; like ``subprocess.run(..., capture_output=True, text=True)``.

    ``entry`` ("module:function", called with ``args``) is the program: ``hnf``'s ``main`` unless a
    test of this runner names another. ``address_limit`` None: no limit.
    Raises ``subprocess.TimeoutExpired`` (after killing the child) when it runs past ``timeout``
    seconds; a child ended by a signal has a negative return code.
    """
    with tempfile.TemporaryDirectory(prefix="hnf-forked-") as streams:
        out, err = str(Path(streams) / "stdout"), str(Path(streams) / "stderr")
        child = _context().Process(target=_child,
                                   args=(entry, list(args), str(cwd), dict(env), address_limit, out, err))
        child.start()
        child.join(timeout)
        if child.exitcode is None:
            child.kill()
            child.join()
            raise subprocess.TimeoutExpired(["hnf", *args], timeout,
                                            output=Path(out).read_text(errors="replace"),
                                            stderr=Path(err).read_text(errors="replace"))
        return subprocess.CompletedProcess(["hnf", *args], child.exitcode,
                                           Path(out).read_text(errors="replace"),
                                           Path(err).read_text(errors="replace"))


# what the shell's `hnf` runs under :func:`serving_hnf`: a client that starts in milliseconds (no torch)
CLIENT = """
import os, sys
from multiprocessing.connection import Client
connection = Client(os.environ["HNF_FORKED_ADDRESS"], authkey=bytes.fromhex(os.environ["HNF_FORKED_KEY"]))
connection.send((sys.argv[1:], os.getcwd(), dict(os.environ)))
code, out, err = connection.recv()
sys.stdout.write(out)
sys.stderr.write(err)
sys.exit(code)
"""


@contextlib.contextmanager
def serving_hnf(folder: Path, timeout: float = 900) -> Iterator[dict[str, str]]:
    """Serve ``hnf`` runs to shell commands: yields the environment a client (``python -c CLIENT
    ARGS``) needs to have ``hnf ARGS`` run by :func:`run_hnf` (no address limit) in its folder and
    environment, its streams written back and its exit code its own."""
    address = str(folder / "hnf-forked.sock")
    key = secrets.token_bytes(16)
    listener = multiprocessing.connection.Listener(address, family="AF_UNIX", authkey=key)

    stopping = threading.Event()

    def serve() -> None:
        while not stopping.is_set():
            try:
                connection = listener.accept()
            except (OSError, EOFError, multiprocessing.AuthenticationError):
                continue
            with connection:
                try:
                    args, cwd, env = connection.recv()
                except EOFError:  # the wake-up call below, or a client that gave up
                    continue
                try:
                    result = run_hnf(args, Path(cwd), env, None, timeout)
                    connection.send((result.returncode, result.stdout, result.stderr))
                except subprocess.TimeoutExpired as exc:
                    connection.send((124, exc.output or "", f"{exc.stderr or ''}forked_cli: timed out\n"))

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield {"HNF_FORKED_ADDRESS": address, "HNF_FORKED_KEY": key.hex()}
    finally:
        stopping.set()
        with contextlib.suppress(OSError):  # wakes the blocked accept()
            multiprocessing.connection.Client(address, family="AF_UNIX", authkey=key).close()
        thread.join(30)
        listener.close()
