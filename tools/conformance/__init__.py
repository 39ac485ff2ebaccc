"""Protocol conformance: numbered clauses of the project's specifications, run against a device.

A suite (`Suite`) is an ordered list of clauses for one device face; each
`Clause` cites the section of the specification it comes from and has a
`run(ctx)` that talks to the device over the wire only and returns a
`Verdict` ("pass", "fail" or "n/a", with the evidence). `run_suite` runs the
clauses in order, each with a time limit, turns any exception into a failed
verdict (the runner never crashes on a clause), and returns a `Report`
(a table for people, JSON for machines).

Clause ids: `<PREFIX>-<section>.<n>`, where <section> is the number of the
top-level (`##`) heading of the spec the clause comes from, counting the
spec's `##` headings from 1 (`###` headings are <section>.1, .2, ...), and
<n> numbers the clauses of that section. A clause names its spec section by
number (`spec="2.1"`) and the suite turns it into the heading's text, so a
renamed or renumbered spec is noticed (`Suite.check_spec_refs`).

Adding a suite: a module exposing `SUITE = Suite(...)`, listed in
`SUITE_MODULES`. Its `connect(target)` is a context manager yielding the
context the clauses receive (a `ClauseContext`); it raises `TargetError` for
a target it cannot use (bad configuration, not a device failure).
"""
from __future__ import annotations

import importlib
import json
import re
import threading
import time
import traceback
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

STATUSES = ("pass", "fail", "n/a")
DEFAULT_CLAUSE_TIMEOUT_S = 60.0
# A clause that ignores its deadline is abandoned this long after it (its thread lives on).
HARD_TIMEOUT_GRACE_S = 2.0
TABLE_EVIDENCE_CHARS = 240

# Every suite the `hil conformance` command knows, by name -> module exposing SUITE.
SUITE_MODULES: dict[str, str | None] = {
    "pump-serial": "tools.conformance.pump_serial",
    "pump-can": "tools.conformance.pump_can",
    "bis": "tools.conformance.bis",
}

_CLAUSE_ID = re.compile(r"[A-Z][A-Z0-9]*-(\d+)\.(\d+)")
_SPEC_SECTION = re.compile(r"\d+(\.\d+)?")
_REPO_ROOT = Path(__file__).resolve().parents[2]


class SuiteUnavailable(LookupError):
    """The suite is registered but not written yet."""


class TargetError(ValueError):
    """The target cannot be used as given (configuration, not a device failure)."""


class ClauseFailed(Exception):
    """Raised inside a clause: the clause fails with this message as evidence."""


class NotApplicable(Exception):
    """Raised inside a clause: the clause does not apply to this device (the reason)."""


class ClauseTimeout(ClauseFailed):
    """A context helper found the clause's deadline passed."""


@dataclass(frozen=True)
class Verdict:
    status: str          # "pass", "fail" or "n/a"
    evidence: str = ""

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"verdict status must be one of {', '.join(STATUSES)}, got {self.status!r}")


def passed(evidence: str = "") -> Verdict:
    return Verdict("pass", evidence)


def failed(evidence: str) -> Verdict:
    return Verdict("fail", evidence)


def not_applicable(reason: str) -> Verdict:
    return Verdict("n/a", reason)


class Checks:
    """Evidence for one clause: notes, expectations (all are checked, every
    failure is reported), and requirements (stop the clause at once)."""

    def __init__(self):
        self.lines: list[str] = []
        self.failures: list[str] = []

    def note(self, text: str) -> None:
        self.lines.append(text)

    def expect(self, ok: bool, text: str, expected: str = "") -> bool:
        """Record `text` as met, or as a failure (then with what was `expected`)."""
        if ok:
            self.lines.append(text)
        else:
            self.failures.append(f"{text} (expected {expected})" if expected else text)
        return bool(ok)

    def require(self, ok: bool, text: str, expected: str = "") -> None:
        """Like expect, but a failure ends the clause here."""
        if not self.expect(ok, text, expected):
            raise ClauseFailed(self.evidence())

    def evidence(self) -> str:
        parts = [f"FAILED: {f}" for f in self.failures] + self.lines
        return "; ".join(parts)

    def verdict(self) -> Verdict:
        return Verdict("fail" if self.failures else "pass", self.evidence())


@dataclass(frozen=True)
class Clause:
    id: str                       # "ASENA-3.2"
    title: str
    spec_ref: str                 # "protocol/spec/asena.md §3 Conversation and timing"
    run: Callable[["ClauseContext"], Verdict]
    timeout_s: float | None = None   # None: the suite's default


@dataclass(frozen=True)
class Target:
    """Where the device is: the rig's endpoints file contents, or a port / bus.

    `speed`: simulated seconds per wall second of an emulated device in
    realtime (None: from the endpoints, else 1). `options`: suite options
    (e.g. max_wait_s, master_node_id), each suite documents its own.
    """

    endpoints: dict | None = None
    port: str | None = None
    can: dict | None = None
    node_id: int | None = None
    eds: str | None = None
    speed: float | None = None
    options: dict = field(default_factory=dict)

    def describe(self) -> str:
        parts = []
        if self.endpoints is not None:
            parts.append("endpoints file")
        if self.port:
            parts.append(f"port {self.port}")
        if self.can is not None:
            parts.append(f"CAN {json.dumps(self.can)}")
        if self.node_id is not None:
            parts.append(f"node {self.node_id}")
        if self.speed is not None:
            parts.append(f"speed {self.speed:g}")
        return ", ".join(parts) or "no target"


class ClauseContext:
    """Base of a suite's context: the clause's deadline and wall-clock waits.

    Suites subclass it with their link to the device. Every wait a context
    offers checks the deadline, so a clause stuck waiting ends itself.
    """

    def __init__(self):
        self.deadline: float | None = None
        self._timeout_s = float("inf")
        self.clause: Clause | None = None
        self.description = ""        # what the context is connected to, for the report

    def begin_clause(self, clause: Clause, deadline: float) -> None:
        self.clause, self.deadline = clause, deadline
        self._timeout_s = deadline - time.monotonic()

    def end_clause(self, clause: Clause) -> None:
        """Hook: put the device back in a known state after a clause (suites override)."""

    def check_time(self) -> None:
        if self.deadline is not None and time.monotonic() > self.deadline:
            raise ClauseTimeout(f"the clause's time limit ({self._timeout_s:.3g} s) passed")

    def time_left_s(self) -> float:
        return float("inf") if self.deadline is None else self.deadline - time.monotonic()

    def sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            self.check_time()
            left = end - time.monotonic()
            if left <= 0:
                return
            time.sleep(min(left, 0.05))

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
        end = time.monotonic() + timeout_s
        while True:
            if predicate():
                return True
            self.check_time()
            if time.monotonic() >= end:
                return False
            time.sleep(poll_s)


@dataclass(frozen=True)
class ClauseResult:
    id: str
    title: str
    spec_ref: str
    status: str
    evidence: str
    duration_s: float


def target_speed(target: Target) -> float:
    """Simulated seconds per wall second of the device: `target.speed`, else the
    endpoints' realtime speed, else 1 (a real device). A lockstep device cannot
    be tested (its clock waits for a controller): TargetError."""
    if target.speed is not None:
        if not target.speed > 0:
            raise TargetError(f"speed must be > 0, got {target.speed!r}")
        return float(target.speed)
    endpoints = target.endpoints or {}
    if endpoints.get("clock") == "lockstep":
        raise TargetError("the device runs in lockstep (its clock waits for a controller); "
                          "conformance needs a realtime device, e.g. hil pump --clock realtime")
    return float(endpoints.get("speed", 1.0))


def spec_sections(spec_path: Path) -> dict[str, str]:
    """{"2": "Frame", "2.1": "Receiving (AsenaDecoder)", ...} from a spec's headings."""
    sections: dict[str, str] = {}
    top = sub = 0
    for line in Path(spec_path).read_text(encoding="utf-8").splitlines():
        if line.startswith("## "):
            top, sub = top + 1, 0
            sections[str(top)] = line[3:].strip().replace("`", "")
        elif line.startswith("### ") and top:
            sub += 1
            sections[f"{top}.{sub}"] = line[4:].strip().replace("`", "")
    return sections


class Suite:
    """An ordered registry of clauses for one device face."""

    def __init__(self, name: str, title: str, spec_path: str,
                 connect: Callable[[Target], AbstractContextManager],
                 default_timeout_s: float = DEFAULT_CLAUSE_TIMEOUT_S):
        self.name = name
        self.title = title
        self.spec_path = spec_path              # relative to the repository root
        self.connect = connect
        self.default_timeout_s = default_timeout_s
        self.clauses: list[Clause] = []
        path = _REPO_ROOT / spec_path
        self._sections = spec_sections(path) if path.exists() else {}

    def clause(self, clause_id: str, title: str, spec: str, timeout_s: float | None = None):
        """Decorator: register `run(ctx) -> Verdict` as a clause citing spec section `spec`."""
        def register(run):
            self.add(clause_id, title, spec, run, timeout_s)
            return run
        return register

    def add(self, clause_id: str, title: str, spec: str, run, timeout_s: float | None = None) -> Clause:
        m = _CLAUSE_ID.fullmatch(clause_id)
        if not m:
            raise ValueError(f"clause id {clause_id!r}: expected PREFIX-<section>.<n>, e.g. ASENA-3.2")
        if any(c.id == clause_id for c in self.clauses):
            raise ValueError(f"clause id {clause_id} registered twice in suite {self.name}")
        if not _SPEC_SECTION.fullmatch(spec) or spec.split(".")[0] != m.group(1):
            raise ValueError(f"clause {clause_id}: spec section {spec!r} must be <section>[.<sub>] "
                             f"with <section> = {m.group(1)} (the id's section)")
        heading = self._sections.get(spec)
        if self._sections and heading is None:
            raise ValueError(f"clause {clause_id}: {self.spec_path} has no section {spec}")
        file_name = Path(self.spec_path).name
        spec_ref = f"{file_name} §{spec} {heading}" if heading else f"{file_name} §{spec}"
        clause = Clause(clause_id, title, spec_ref, run, timeout_s)
        self.clauses.append(clause)
        return clause

    def select(self, clause_ids: Iterable[str] | None) -> list[Clause]:
        """The clauses named (in suite order), all when None; ValueError for an unknown id."""
        if not clause_ids:
            return list(self.clauses)
        wanted = {i.upper() for i in clause_ids}
        known = {c.id for c in self.clauses}
        unknown = sorted(wanted - known)
        if unknown:
            raise ValueError(f"unknown clause {', '.join(unknown)} for suite {self.name} "
                             f"(see `hil conformance {self.name} --list`)")
        return [c for c in self.clauses if c.id in wanted]

    def listing(self) -> str:
        width = max((len(c.id) for c in self.clauses), default=2)
        lines = [f"{self.name}: {self.title} ({self.spec_path}), {len(self.clauses)} clauses"]
        lines += [f"{c.id:<{width}}  {c.title}  [{c.spec_ref}]" for c in self.clauses]
        return "\n".join(lines)


def get_suite(name: str) -> Suite:
    """The registered suite `name`; KeyError if unknown, SuiteUnavailable if reserved."""
    if name not in SUITE_MODULES:
        raise KeyError(f"unknown suite {name!r}; accepted: {', '.join(SUITE_MODULES)}")
    module = SUITE_MODULES[name]
    if module is None:
        raise SuiteUnavailable(f"the {name} conformance suite is not yet available")
    return importlib.import_module(module).SUITE


@dataclass
class Report:
    suite: str
    title: str
    spec: str
    target: str
    results: list[ClauseResult]
    started_unix_s: float
    duration_s: float

    def counts(self) -> dict[str, int]:
        return {status: sum(r.status == status for r in self.results) for status in STATUSES}

    @property
    def ok(self) -> bool:
        return not any(r.status == "fail" for r in self.results)

    def to_json(self) -> dict:
        return {"suite": self.suite, "title": self.title, "spec": self.spec, "target": self.target,
                "started_unix_s": round(self.started_unix_s, 3), "duration_s": round(self.duration_s, 3),
                "counts": self.counts(), "ok": self.ok,
                "clauses": [{**asdict(r), "duration_s": round(r.duration_s, 3)} for r in self.results]}

    def write_json(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1) + "\n", encoding="utf-8")

    def table(self) -> str:
        width = max([len(r.id) for r in self.results] + [6])
        lines = [f"{self.suite} conformance: {self.title} ({self.spec})", f"target: {self.target}",
                 f"{'CLAUSE':<{width}}  RESULT  SECONDS  TITLE"]
        for r in self.results:
            lines.append(f"{r.id:<{width}}  {r.status:<6}  {r.duration_s:7.2f}  {r.title}")
            evidence = r.evidence if r.status == "fail" else _shorten(r.evidence, TABLE_EVIDENCE_CHARS)
            lines.append(f"{'':<{width}}  {r.spec_ref}: {evidence}")
        c = self.counts()
        lines.append(f"{len(self.results)} clauses: {c['pass']} pass, {c['fail']} fail, {c['n/a']} n/a "
                     f"in {self.duration_s:.1f} s")
        return "\n".join(lines)


def _shorten(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[:limit - 3] + "..."


def exception_summary(error: BaseException) -> str:
    """`Type: message (at file:line in function)`: the evidence of a clause that raised."""
    text = "".join(traceback.format_exception_only(type(error), error)).strip()
    frames = traceback.extract_tb(error.__traceback__)
    if frames:
        last = frames[-1]
        try:
            where = str(Path(last.filename).resolve().relative_to(_REPO_ROOT))
        except ValueError:
            where = last.filename
        text += f" (at {where}:{last.lineno} in {last.name})"
    return text


def run_clause(clause: Clause, ctx: ClauseContext, timeout_s: float) -> ClauseResult:
    """Run one clause in a worker thread with a deadline; never raises."""
    box: dict = {}

    def work():
        try:
            verdict = clause.run(ctx)
            if not isinstance(verdict, Verdict):
                verdict = failed(f"clause returned {verdict!r} instead of a Verdict")
        except NotApplicable as reason:
            verdict = not_applicable(str(reason))
        except ClauseFailed as failure:
            verdict = failed(str(failure))
        except BaseException as error:     # a clause's crash is its failure, never the runner's
            verdict = failed(f"raised {exception_summary(error)}")
        box["verdict"] = verdict

    start = time.monotonic()
    ctx.begin_clause(clause, start + timeout_s)
    worker = threading.Thread(target=work, name=f"clause {clause.id}", daemon=True)
    worker.start()
    worker.join(timeout_s + HARD_TIMEOUT_GRACE_S)
    verdict = box.get("verdict")
    if verdict is None:
        verdict = failed(f"did not finish within {timeout_s:g} s (abandoned)")
    elif isinstance(verdict, Verdict) and verdict.status == "fail" and time.monotonic() > start + timeout_s:
        verdict = failed(f"timed out after {timeout_s:g} s: {verdict.evidence}")
    try:
        ctx.end_clause(clause)
    except BaseException as error:         # clean-up trouble is evidence too
        verdict = Verdict(verdict.status if verdict.status != "pass" else "fail",
                          f"{verdict.evidence}; clean-up after the clause raised {exception_summary(error)}")
    return ClauseResult(clause.id, clause.title, clause.spec_ref, verdict.status, verdict.evidence,
                        time.monotonic() - start)


def run_suite(suite: Suite, target: Target, clause_ids: Iterable[str] | None = None,
              clause_timeout_s: float | None = None,
              on_result: Callable[[ClauseResult], None] | None = None) -> Report:
    """Connect to the target, run the selected clauses in order, return the report.

    Raises ValueError for unknown clause ids and TargetError (or the link's
    own error, e.g. protocol.links.LinkError) when the target cannot be opened.
    """
    clauses = suite.select(clause_ids)
    started, t0 = time.time(), time.monotonic()
    results: list[ClauseResult] = []
    with suite.connect(target) as ctx:
        description = getattr(ctx, "description", "") or target.describe()
        for clause in clauses:
            timeout_s = clause_timeout_s or clause.timeout_s or suite.default_timeout_s
            result = run_clause(clause, ctx, timeout_s)
            results.append(result)
            if on_result is not None:
                on_result(result)
    return Report(suite.name, suite.title, suite.spec_path, description, results, started,
                  time.monotonic() - t0)
