"""Co-scheduled runs: every node of the bench in the bench's own process, as a greenlet.

``canloop run SCENARIO --exec co-scheduled`` (virtual time only). The node is started as
``python -m MODULE ARGS`` would start it — the same module's ``__main__``, run with the
same arguments (:func:`run_as_main`) — but inside a greenlet of this process, on a bus that
:mod:`canloop.embedded.in_process` connects to the hub's lockstep by function call. The
:class:`CoScheduledSupervisor` keeps the :class:`~bench.harness.supervisor.Supervisor`'s
bookkeeping (records, exit codes, heartbeat events, stats files, summary.json) with a
greenlet where a process was.

What differs from process mode, on purpose:

- node faults (``kill``, ``hang``, ``restart``) act on OS processes: a plan that has any is
  refused with a one-line error (frame faults run as in process mode, inside the nodes);
- a node's log records go to its ``logs/NODE.log`` as in process mode, but at the bench's
  logging level (one logging configuration per process), and what it prints goes to the
  bench's own output;
- ``summary.json`` gives every node the bench's pid, and the run's CPU time is the bench
  process's (it is every node's).
"""

from __future__ import annotations

import builtins
import importlib.util
import logging
import os
import sys
import time
import traceback
from pathlib import Path
from typing import IO, Any

import greenlet

from bench.harness.supervisor import Supervisor
from bench.scenarios.processes import ProcessSpec
from canloop.com.matrix import Matrix
from canloop.embedded.in_process import CoScheduler
from canloop.faults.plan import NODE_KINDS, FaultPlan, FaultPlanError

log = logging.getLogger(__name__)

EXECUTIONS = ("process", "co-scheduled")
KILLED = -9  # the exit code of a node greenlet the bench ended (as SIGKILL's would be)


class CoScheduledError(ValueError):
    """A run that co-scheduled execution cannot do; the message says why and what to use."""


def check_plan(plan: FaultPlan, where: object) -> None:
    """Refuse a fault plan with node faults (``where`` names it in the message)."""
    kinds = sorted({f.kind for f in plan.faults if f.kind in NODE_KINDS})
    if kinds:
        raise CoScheduledError(
            f"{where}: node faults ({', '.join(kinds)}) act on a node's process; "
            "co-scheduled nodes have none: run with --exec process"
        )


def check_co_scheduled(processes: tuple[ProcessSpec, ...], dbc: str) -> None:
    """Refuse what only process mode can do, before anything starts."""
    for spec in processes:
        if not spec.faults:
            continue
        try:
            plan = FaultPlan.load(spec.faults, Matrix.load(dbc))
        except FaultPlanError:
            continue  # the node says what is wrong with it, as in process mode
        check_plan(plan, spec.faults)


class NodeGreenlet:
    """One node's ``python -m MODULE ARGS``, run in a greenlet; looks like a ``Popen``."""

    def __init__(
        self, scheduler: CoScheduler, name: str, module: str, args: list[str], log_file: IO[bytes]
    ) -> None:
        self.scheduler = scheduler
        self.name = name
        self.module = module
        self.args = args
        self.log_file = log_file
        self.pid = os.getpid()
        self.returncode: int | None = None
        self.glet = scheduler.spawn(self._main)

    def _main(self) -> None:
        sys.argv = [self.module, *self.args]  # read by the node's argument parser at once
        try:
            run_as_main(self.module)
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except greenlet.GreenletExit:
            code = KILLED
        except KeyboardInterrupt:
            self.returncode = 130
            self.scheduler.driver.throw(KeyboardInterrupt())  # Ctrl-C stops the bench
            return
        except Exception:  # a crash: exit code 1 and its traceback in the node's log
            self.log_file.write(traceback.format_exc().encode())
            self.log_file.flush()
            code = 1
        self.returncode = code

    # -- what the Supervisor asks of a process -------------------------------------------
    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int | None:
        return self.returncode

    def send_signal(self, _sig: int) -> None:
        self.kill()

    def kill(self) -> None:
        """End the node now: its ``finally`` blocks run (its bus leaves the hub)."""
        if not self.glet.dead:
            self.scheduler.kill(self.glet)
        if self.returncode is None:
            self.returncode = KILLED


def run_as_main(module: str) -> None:
    """What ``python -m module`` runs, run here: the module's (or its package's
    ``__main__``'s) source, compiled from its file, as ``__main__``. From the file rather
    than through :mod:`runpy`'s loader: under pytest the loader of a plugin's package is
    pytest's assertion-rewriting hook, which cannot hand runpy the code."""
    spec = importlib.util.find_spec(module)
    if spec is not None and spec.submodule_search_locations is not None:
        spec = importlib.util.find_spec(f"{module}.__main__")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError(f"no module named {module!r} to run")
    path = Path(spec.origin)
    code = compile(path.read_text(), str(path), "exec")
    namespace = {"__name__": "__main__", "__file__": str(path), "__spec__": spec,
                 "__package__": spec.parent, "__builtins__": builtins}  # fmt: skip
    exec(code, namespace)


class NodeLogRouter(logging.Handler):
    """Each log record of a node's greenlet into that node's log file."""

    def __init__(self) -> None:
        super().__init__()
        self.nodes: dict[greenlet.greenlet, NodeGreenlet] = {}

    def emit(self, record: logging.LogRecord) -> None:
        node = self.nodes.get(greenlet.getcurrent())
        if node is None or node.log_file.closed:
            return
        stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(record.created))
        line = f"{stamp} {node.name} {record.levelname} {record.getMessage()}\n"
        node.log_file.write(line.encode())


class CoScheduledSupervisor(Supervisor):
    """:class:`Supervisor` for nodes that are greenlets of this process."""

    def __init__(
        self,
        specs: tuple[ProcessSpec, ...],
        bus_spec: str,
        dbc: str,
        log_dir: Any,
        scheduler: CoScheduler,
    ) -> None:
        super().__init__(specs, bus_spec, dbc, log_dir)
        self.scheduler = scheduler
        self.router = NodeLogRouter()
        self._argv_before = sys.argv

    def start(self) -> None:
        logging.getLogger().addHandler(self.router)
        super().start()

    def _launch(self, spec: ProcessSpec, argv: list[str], log_file: IO[bytes]) -> NodeGreenlet:
        _python, _m, module, *args = argv
        node = NodeGreenlet(self.scheduler, spec.name, module, args, log_file)
        self.router.nodes[node.glet] = node
        return node

    def _plan_node_faults(self, spec: ProcessSpec) -> None:
        """None to plan: :func:`check_co_scheduled` refused them before the run."""

    def crashed(self) -> str | None:
        """As a process supervisor's, with the exits noticed now: a node greenlet that
        ended before it joined leaves virtual time at 0, where no bench tick notices it."""
        self.notice_exits(self.elapsed(), self.sim_time)
        return super().crashed()

    def stop(self, grace: float = 5.0) -> None:
        """Let the nodes run on until they have stopped by themselves (the bench's STOP) or
        ``grace`` seconds of wall time have passed, then end the rest."""
        try:
            self.scheduler.run_others(grace)
            for name in self.alive():
                self.records[name].event(self.elapsed(), "ended by the bench")
                self.processes[name].kill()
            self.poll({n: False for n in self.processes})
        finally:
            sys.argv = self._argv_before
            logging.getLogger().removeHandler(self.router)
            for handle in self._logs:
                handle.close()
