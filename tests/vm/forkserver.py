"""A fork server for a Python node inside the VM: its imports paid once, each run a fork.

Why: ``etcs-hil test`` starts the firmware under test afresh for every scenario, and a fresh
Python process needs 15-40 s in the VM just to import python-can, cantools and numpy (see
``tests/vm/README.md``). When the firmware is the reference ECU, that is minutes for a suite
of 13. So ``conformance_vm.py`` imports ``controller.cli`` once and :func:`serve` forks a child
per run that calls the very ``main(argv)`` the ``etcs-controller`` console script calls: a
separate OS process with its own socket, signals and exit code, started in milliseconds.

The ECU command ``etcs-hil test`` runs is the client (``python -S forkserver.py run SOCKET NAME
-- ARGV...``, stdlib only, so it starts in 1-2 s in the VM). It hands the server its own stdin,
stdout and stderr (``SCM_RIGHTS``), its working folder and environment, the NAME of the
``main`` to run (the server holds a few) and ARGV; the child runs on those descriptors, so its
``READY`` line reaches ``etcs-hil test`` directly. The
client forwards SIGTERM and SIGINT to the child and exits with the child's code (128 + N for
a signal N). If the client itself is killed (``etcs-hil test``'s SIGKILL after its grace), the
server sees the connection close and kills the child: nothing outlives the test.

Only the standard library is imported at the top: the client runs under ``python -S``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sys
import time
from collections.abc import Callable, Sequence

#: One request: JSON of argv, cwd and env, plus three descriptors.
MAX_REQUEST_BYTES = 1 << 20
POLL_S = 0.01


def serve(path: str, mains: dict[str, Callable[[list[str]], int]], *, ready: Callable[[], None] | None = None) -> None:
    """Accept clients on the UNIX socket ``path`` one at a time, forever; fork ``mains[name](argv)`` for each."""
    import gc
    import select

    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(4)
    if ready is not None:
        ready()
    while True:
        conn, _ = listener.accept()
        fds: list[int] = []
        try:
            message, fds, _flags, _addr = socket.recv_fds(conn, MAX_REQUEST_BYTES, 3)
            request = json.loads(message.decode())
            if len(fds) != 3:
                raise ValueError(f"expected 3 descriptors, got {len(fds)}")
            main = mains[str(request["main"])]
        except (OSError, ValueError, KeyError) as error:
            print(f"forkserver: bad request: {error!r}", file=sys.stderr, flush=True)
            for fd in fds:
                os.close(fd)
            conn.close()
            continue
        sys.stdout.flush()
        sys.stderr.flush()
        gc.collect()
        gc.freeze()  # the child's collector then leaves the shared pages alone (no copy-on-write storm)
        pid = os.fork()
        if pid == 0:
            _child(main, request, fds)  # never returns
        gc.unfreeze()
        for fd in fds:
            os.close(fd)
        code = _supervise(conn, pid, select)
        with contextlib.suppress(OSError):
            conn.sendall(f"exit {code}\n".encode())
        conn.close()


def _supervise(conn: socket.socket, pid: int, select: object) -> int:
    """Tell the client the child's pid, then wait for the child; kill it if the client goes away."""
    try:
        conn.sendall(f"pid {pid}\n".encode())
    except OSError:
        os.kill(pid, signal.SIGKILL)
    client_gone = False
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done == pid:
            code = os.waitstatus_to_exitcode(status)
            return code if code >= 0 else 128 - code
        if not client_gone:
            readable, _, _ = select.select([conn], [], [], POLL_S)  # type: ignore[attr-defined]
            if readable and not conn.recv(1):  # EOF: the client was killed
                client_gone = True
                os.kill(pid, signal.SIGKILL)
        else:
            time.sleep(POLL_S)


def _child(main: Callable[[list[str]], int], request: dict[str, object], fds: Sequence[int]) -> None:
    code = 70
    try:
        for target, fd in enumerate(fds):
            os.dup2(fd, target)
        os.closerange(3, 65536)
        sys.stdin = open(0, closefd=False)  # noqa: SIM115
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD, signal.SIGPIPE):
            signal.signal(signum, signal.SIG_DFL)
        os.environ.clear()
        os.environ.update({str(k): str(v) for k, v in dict(request["env"]).items()})  # type: ignore[call-overload]
        os.chdir(str(request["cwd"]))
        code = int(main([str(word) for word in request["argv"]]) or 0)  # type: ignore[attr-defined]
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException as exc:  # report anything, then leave: this is a child
        print(f"forkserver child: {type(exc).__name__}: {exc}", file=sys.stderr)
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def run(path: str, name: str, argv: list[str]) -> int:
    """The client: hand ARGV and our descriptors to the server, forward signals, return the child's code."""
    pending: list[int] = []
    child: list[int] = []

    def forward(signum: int, _frame: object) -> None:
        if child:
            os.kill(child[0], signum)
        else:
            pending.append(signum)

    signal.signal(signal.SIGTERM, forward)
    signal.signal(signal.SIGINT, forward)
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    conn.connect(path)
    cwd = os.getcwd()  # noqa: PTH109  # no pathlib: the client starts bare
    request = {"main": name, "argv": argv, "cwd": cwd, "env": dict(os.environ)}
    socket.send_fds(conn, [json.dumps(request).encode()], [0, 1, 2])
    replies = conn.makefile("rb")
    words = replies.readline().split()
    if len(words) != 2 or words[0] != b"pid":
        print(f"forkserver: the server did not start the node ({words!r})", file=sys.stderr)
        return 70
    child.append(int(words[1]))
    for signum in pending:
        os.kill(child[0], signum)
    words = replies.readline().split()
    if len(words) != 2 or words[0] != b"exit":
        print(f"forkserver: the server lost the node ({words!r})", file=sys.stderr)
        return 70
    return int(words[1])


if __name__ == "__main__":
    if len(sys.argv) < 5 or sys.argv[1] != "run" or sys.argv[4] != "--":
        print("usage: python -S forkserver.py run SOCKET NAME -- ARGV...", file=sys.stderr)
        sys.exit(2)
    sys.exit(run(sys.argv[2], sys.argv[3], sys.argv[5:]))
