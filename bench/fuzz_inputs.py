"""Fuzzed input at scale (issue 26 item 3): N generated hostile or broken inputs against the API,
and the worker-side step on every one the API accepts.

Property of every case: the API never answers 5xx (each refusal is a 4xx with a reason in the
body), and where it accepts a case, the step a worker would run first on it either succeeds or
fails with one of the project's own errors, stored as the job's (scene's, evaluation's) reason,
never with an unhandled exception.

The cases are the Hypothesis strategies of tests/service/fuzz_strategies.py (the suite runs a
few hundred of them in tests/service/test_fuzz_inputs.py); the harness is
tests/service/fuzz_harness.py. To be fast it is all in one process: FastAPI's TestClient on a
SQLite database in a temp folder (on /dev/shm where there is one: commits and deletes cost no
disk I/O), the Celery send replaced at the queue boundary only (jobs and evaluations are stored
and queued, never executed), and the worker-side step called directly:
claim, images from SQL, the job's config, ingest (everything ``localize_scene`` does before SfM
but the gallery); for evaluations ``plan_evaluation`` itself and the first planned scenes'
claim, config, ingest and score record. Upload caps are small (2 MiB zip, 4 MiB inflated, 40
members, 1 MP per image), so zip bombs fit in the run.

Prints per category the cases, the answers by class (2xx / 4xx / 5xx), the worker steps (ok /
refused / unhandled) and the seconds; then the first failures with their evidence. Exits 1 if
any case answered 5xx, a refusal gave no reason, a worker step raised an unhandled exception,
or another property broke (a refused upload's files left behind, a task not sent exactly once).

    python bench/fuzz_inputs.py [--cases 10000] [--seed 0] [--show 5] [--reasons 5] [--verbose]
    python bench/fuzz_inputs.py --only evaluation --database-url postgresql+psycopg://...
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
import sys
import tempfile
import time
import warnings
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

# `python bench/x.py` puts bench/ first on sys.path, where bench/service.py would shadow the
# package; the shared strategies and harness live beside the service tests (bench -> tests).
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "service"))

from fuzz_harness import Harness, Outcome  # noqa: E402
from fuzz_strategies import (  # noqa: E402
    evaluation_cases,
    form_cases,
    options_cases,
    upload_cases,
)
from hypothesis import HealthCheck, Phase, given, seed, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

# Share of the cases per category (uploads cost the most: a zip, extraction, SQL, ingest).
CATEGORIES: dict[str, tuple[float, st.SearchStrategy]] = {
    "uploads (zip, members, images)": (0.35, upload_cases()),
    "uploads (multipart form)": (0.10, form_cases()),
    "job options": (0.30, options_cases()),
    "evaluation folders": (0.25, evaluation_cases()),
}


@dataclass
class Tally:
    cases: int = 0
    answers: Counter[str] = field(default_factory=Counter)  # "2xx", "4xx", "5xx"
    worker: Counter[str] = field(default_factory=Counter)  # ok, refused, unhandled
    statuses: Counter[int] = field(default_factory=Counter)
    reasons: Counter[str] = field(default_factory=Counter)  # of the refusals, digits as #
    failures: list[Outcome] = field(default_factory=list)
    seconds: float = 0.0

    def add(self, o: Outcome) -> None:
        self.cases += 1
        self.answers[f"{o.status // 100}xx"] += 1
        self.statuses[o.status] += 1
        if o.reason:
            self.reasons[re.sub(r"\s+", " ", re.sub(r"\d+", "#", o.reason))[:90]] += 1
        if o.worker is not None:
            self.worker[o.worker] += 1
        if o.failed:
            self.failures.append(o)


@contextlib.contextmanager
def quiet_stderr(enabled: bool) -> Iterator[None]:
    """libjpeg and libpng print a line per corrupt image straight to fd 2: thousands here."""
    if not enabled:
        yield
        return
    saved = os.dup(2)
    with open(os.devnull, "wb") as null:
        os.dup2(null.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def run_category(h: Harness, name: str, strategy: st.SearchStrategy, n: int,
                 seed_value: int) -> Tally:
    tally = Tally()

    # Generation only: every failure is recorded (not raised, not shrunk), so all n cases run.
    @seed(seed_value)
    @settings(max_examples=n, phases=[Phase.generate], database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(case=strategy)
    def one(case: object) -> None:
        tally.add(h.run(name, case))

    t0 = time.perf_counter()
    one()
    tally.seconds = time.perf_counter() - t0
    return tally


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=10_000, help="total cases, all categories")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--show", type=int, default=5, help="failures printed per category")
    ap.add_argument("--verbose", action="store_true", help="keep libjpeg/libpng/log noise")
    ap.add_argument("--reasons", type=int, default=0, help="most common refusals to print")
    ap.add_argument("--database-url", help="an empty database instead of SQLite in a temp dir "
                    "(e.g. a fresh PostgreSQL one: its JSON and VARCHAR are stricter)")
    ap.add_argument("--tmp", type=Path, default=Path("/dev/shm") if Path("/dev/shm").is_dir()
                    else None, help="where the run's database and folders go (default: "
                    "/dev/shm, a RAM disk: commits and deletes cost no disk I/O)")
    ap.add_argument("--only", choices=sorted({name.split()[0] for name in CATEGORIES}),
                    help="one family: uploads, job, evaluation (all its cases)")
    args = ap.parse_args()
    for key in [k for k in os.environ if k.startswith("GEOLOC_")]:
        del os.environ[key]  # the harness's own settings only
    warnings.simplefilter("ignore")  # zipfile's "Duplicate name", Hypothesis' notes
    if not args.verbose:
        logging.disable(logging.WARNING)
    tallies: dict[str, Tally] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="geoloc-fuzz-", dir=args.tmp) as tmp, \
            Harness(Path(tmp), args.database_url) as h:
        for name, (share, strategy) in CATEGORIES.items():
            if args.only and not name.startswith(args.only):
                continue
            n = max(1, round(args.cases * (share if not args.only else 1.0)))
            with quiet_stderr(not args.verbose):
                tallies[name] = run_category(h, name, strategy, n, args.seed)
            t = tallies[name]
            print(f"{name:32s} {t.cases:6d} cases in {t.seconds:6.1f} s", flush=True)
    total = time.perf_counter() - t0
    _report(tallies, total, args.show, args.reasons)
    return 1 if any(t.failures for t in tallies.values()) else 0


def _report(tallies: dict[str, Tally], seconds: float, show: int, reasons: int) -> None:
    print()
    print("| category | cases | 2xx | 4xx | 5xx | worker ok | refused | unhandled | "
          "other failures | s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, t in tallies.items():
        other = sum(1 for o in t.failures if o.status < 500 and o.worker != "unhandled")
        print(f"| {name} | {t.cases} | {t.answers['2xx']} | {t.answers['4xx']} | "
              f"{t.answers['5xx']} | {t.worker['ok']} | {t.worker['refused']} | "
              f"{t.worker['unhandled']} | {other} | {t.seconds:.0f} |")
    cases = sum(t.cases for t in tallies.values())
    print(f"\n{cases} cases in {seconds:.0f} s ({1000 * seconds / max(cases, 1):.1f} ms a case)")
    for name, t in tallies.items():
        print(f"{name}: statuses {dict(sorted(t.statuses.items()))}")
        for reason, n in t.reasons.most_common(reasons):
            print(f"  {n:5d}  {reason}")
    for name, t in tallies.items():
        for o in t.failures[:show]:
            print(f"\nFAILED [{name}] status {o.status}, worker {o.worker}:")
            for p in o.problems:
                print("   ", p[-2000:].replace("\n", "\n    "))
    failed = sum(len(t.failures) for t in tallies.values())
    print(f"\n{'FAIL' if failed else 'OK'}: {failed} failing case(s)")


if __name__ == "__main__":
    sys.exit(main())
