"""Mutation check: a deliberate small break of the code must fail at least one test.

Run with the project's environment active (the repository is the one holding this script):

    python benchmarks/mutations.py                 # every mutation, one after the other
    python benchmarks/mutations.py --list          # the mutations, their files and tests
    python benchmarks/mutations.py --only drag-half [--only NAME ...]

How: the tracked files (`git ls-files`, with their content in the working tree) are copied once
into a temporary folder, a clean snapshot.  For each mutation a fresh copy of the snapshot gets
the mutation's exact textual replacements (each snippet must occur exactly once in its file,
otherwise the script stops with status 2 before running anything: the code changed and the
mutation must follow it), then

    python -m pytest -q -x -n 0 -p no:cacheprovider TESTS

runs in that copy with PYTHONPATH=<copy>.  Before the tests, a subprocess with the same
environment checks that `jaxquad.__file__` and `tuning.__file__` lie inside the copy (so the
mutated package is the one imported, not the installed one).  A mutation is caught when pytest
exits non-zero with a failing test; the first failing test's node id is then rerun in the clean
snapshot, where it must pass; one that fails there too is not the mutation's doing, so it is
deselected (`--deselect`) and the mutation's tests run again, up to three times.

Output: a Markdown table `| mutation | file | caught by |` on stdout (progress on stderr).
Exit status: 0 when every mutation is caught; 1 when one survives (or its failure also happens
without it, or its run times out); 2 when a snippet does not match or the copy imports the wrong
package.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

GUARDS = "tests/test_mutation_guards.py"
PYTEST = ("-m", "pytest", "-q", "-x", "-n", "0", "-p", "no:cacheprovider", "-rfE")


@dataclass(frozen=True)
class Edit:
    """Replace `old` (which must occur exactly once in `path`) by `new`."""

    path: str
    old: str
    new: str


@dataclass(frozen=True)
class Mutation:
    """A named break: its edits and the tests (files or node ids) that should catch it."""

    name: str
    what: str
    edits: tuple[Edit, ...]
    tests: tuple[str, ...]

    @property
    def files(self) -> str:
        return ", ".join(dict.fromkeys(e.path for e in self.edits))


PHYSICS = ("tests/test_dynamics.py", "tests/test_numpy_baseline.py", GUARDS)

MUTATIONS: tuple[Mutation, ...] = (
    Mutation(
        "st-rule-c-position", "c = 1.5 sqrt(H) -> 1.4 sqrt(H) for the position loop",
        (Edit("jaxquad/control/controllers.py",
              "c_n = 1.5 * jnp.sqrt(self.H_n) if self.c_n is None",
              "c_n = 1.4 * jnp.sqrt(self.H_n) if self.c_n is None"),),
        ("tests/test_controllers.py", GUARDS)),
    Mutation(
        "st-rule-b-attitude", "b = 1.1 H -> 1.02 H for the attitude loop",
        (Edit("jaxquad/control/controllers.py",
              "b_a = 1.1 * self.H_a if self.b_a is None",
              "b_a = 1.02 * self.H_a if self.b_a is None"),),
        ("tests/test_controllers.py", GUARDS)),
    Mutation(
        "drag-half", "drag's 1/2 -> 0.6 in `_drag`",
        (Edit("jaxquad/model/dynamics.py",
              "return (-0.5 * params.air_density * params.drag_area * rel.norm()) * rel",
              "return (-0.6 * params.air_density * params.drag_area * rel.norm()) * rel"),),
        PHYSICS),
    Mutation(
        "mixer-roll-entries", "two entries of the ROLL row swapped (rotors 3 and 4)",
        (Edit("jaxquad/model/dynamics.py",
              "ROLL = (-1.0, 1.0, -1.0, 1.0)",
              "ROLL = (-1.0, 1.0, 1.0, -1.0)"),),
        PHYSICS),
    Mutation(
        "mixer-rows-swapped", "the ROLL and PITCH rows exchanged (still invertible)",
        (Edit("jaxquad/model/dynamics.py",
              "ROLL = (-1.0, 1.0, -1.0, 1.0)\nPITCH = (-1.0, -1.0, 1.0, 1.0)",
              "ROLL = (-1.0, -1.0, 1.0, 1.0)\nPITCH = (-1.0, 1.0, -1.0, 1.0)"),),
        PHYSICS),
    Mutation(
        "spin-flip", "SPIN = (+,-,-,+) -> (+,-,+,-) (the yaw mixing, derived, changes too)",
        (Edit("jaxquad/model/dynamics.py",
              "SPIN = (1.0, -1.0, -1.0, 1.0)",
              "SPIN = (1.0, -1.0, 1.0, -1.0)"),),
        PHYSICS),
    Mutation(
        "gyro-sense", "the gyroscopic moment's sense flipped in `_gyroscopic`",
        (Edit("jaxquad/model/dynamics.py",
              "return Vec3(-h * Omega.y, h * Omega.x, jnp.zeros_like(Omega.x))",
              "return Vec3(h * Omega.y, -h * Omega.x, jnp.zeros_like(Omega.x))"),),
        PHYSICS),
    Mutation(
        "gyro-spin-paper", "the paper's (-1)^(i+1) spin senses in the gyroscopic sum only",
        (Edit("jaxquad/model/dynamics.py",
              "sum(s * _sqrt_pos(fi) for s, fi in zip(SPIN, f))",
              "sum(s * _sqrt_pos(fi) for s, fi in zip((1.0, -1.0, 1.0, -1.0), f))"),),
        PHYSICS),
    Mutation(
        "mc-key-chunk", "a draw's key from its position in the chunk, not its index",
        (Edit("jaxquad/studies/montecarlo.py",
              "idx = _indices(i * c, c, sharding)",
              "idx = _indices(0, c, sharding)"),),
        ("tests/test_montecarlo.py::test_reproducible_from_seed_and_index_independent_of_chunk",
         GUARDS)),
    Mutation(
        "seed-cli", "the CLI's --seed limit 2**63 - 1 -> 2**32 - 1",
        (Edit("jaxquad/cli/commands.py",
              "SEED_MAX = 2 ** 63 - 1",
              "SEED_MAX = 2 ** 32 - 1"),),
        ("tests/test_cli.py", GUARDS)),
    Mutation(
        "seed-config", "the tuning config's seed limit 2**63 - 1 -> 2**32 - 1",
        (Edit("tuning/config.py",
              "lambda v: 0 <= v <= 2 ** 63 - 1)",
              "lambda v: 0 <= v <= 2 ** 32 - 1)"),),
        ("tests/test_fuzz.py::test_fuzz_tune_from_dict", GUARDS)),
    Mutation(
        "io-in-place", "atomic_write writes the target directly (no temporary, no rename)",
        (Edit("jaxquad/io/files.py",
              '''    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)''',
              # the "temporary" is the target itself: written in place, renamed onto itself
              '''    fd, tmp = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666), str(path)'''),),
        ("tests/test_cli.py::test_output_set_defers_only_its_files", GUARDS)),
)


class SetupError(Exception):
    """The script cannot run a mutation as written (a snippet, the import path)."""


def repo_root() -> Path:
    out = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parent)
    if out.returncode != 0:
        raise SetupError(f"not in a git repository: {out.stderr.strip()}")
    return Path(out.stdout.strip())


def snapshot(root: Path, dest: Path) -> None:
    """Copy the tracked files of `root` (their working-tree content) into `dest`."""
    names = subprocess.run(["git", "ls-files", "-z"], capture_output=True, cwd=root,
                           check=True).stdout.decode().split("\0")
    for name in filter(None, names):
        src = root / name
        if not src.is_file():  # tracked but deleted in the working tree
            continue
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest / name)


def check_edits(tree: Path, m: Mutation) -> None:
    """Every snippet of `m` occurs exactly once in its file under `tree`."""
    for e in m.edits:
        path = tree / e.path
        if not path.is_file():
            raise SetupError(f"{m.name}: {e.path} is not in the repository")
        n = path.read_text().count(e.old)
        if n != 1:
            first = e.old.strip().splitlines()[0]
            raise SetupError(f"{m.name}: the snippet {first!r} occurs {n} times in {e.path} "
                             "(expected once): update the mutation to the current code")
    for t in m.tests:
        if not (tree / t.split("::")[0]).is_file():
            raise SetupError(f"{m.name}: test file {t.split('::')[0]} is not tracked")


def apply(tree: Path, m: Mutation) -> None:
    for e in m.edits:
        path = tree / e.path
        path.write_text(path.read_text().replace(e.old, e.new, 1))


def environment(tree: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tree)] + ([env["PYTHONPATH"]]
                                                       if env.get("PYTHONPATH") else []))
    return env


def check_imports(tree: Path) -> None:
    """jaxquad and tuning, imported with the tests' environment, come from `tree`."""
    code = "import jaxquad, tuning; print(jaxquad.__file__); print(tuning.__file__)"
    # from a neutral folder: only PYTHONPATH can lead to the copy
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env=environment(tree), cwd=tempfile.gettempdir())
    if r.returncode != 0:
        raise SetupError(f"cannot import jaxquad from the copy: {r.stderr.strip()[-500:]}")
    for f in r.stdout.split():
        if not Path(f).resolve().is_relative_to(tree.resolve()):
            raise SetupError(f"the copy in {tree} imports {f}, not its own package")


_SUMMARY = re.compile(r"^(FAILED|ERROR) (.+?)(?: - .*)?$")


def first_failure(output: str) -> str | None:
    """The node id of the first FAILED / ERROR line of pytest's short summary."""
    for line in output.splitlines():
        hit = _SUMMARY.match(line)
        if hit:
            return hit.group(2)
    return None


def pytest(tree: Path, tests, timeout: float, extra=()) -> tuple[int | None, str]:
    """(exit status, or None on timeout; combined output)."""
    try:
        r = subprocess.run([sys.executable, *PYTEST, *extra, *tests], capture_output=True,
                           text=True, env=environment(tree), cwd=tree, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        out = e.stdout or ""
        return None, out if isinstance(out, str) else out.decode(errors="replace")
    return r.returncode, r.stdout + r.stderr


def fails_without_mutation(clean: Path, node: str, timeout: float) -> bool:
    """Whether test `node` (or, for a file that failed to collect, its collection) fails in the
    clean snapshot too."""
    extra = () if "::" in node else ("--collect-only",)
    rc, _ = pytest(clean, [node], timeout, extra=extra)
    return rc != 0


def run_one(clean: Path, work: Path, m: Mutation, timeout: float,
            retries: int = 3) -> tuple[bool, str]:
    """(caught, what the table says) for one mutation.

    A failing test that fails in the clean snapshot too is deselected and the run repeated (at
    most `retries` times): another engineer's broken test must not pass for a catch, nor hide
    one."""
    tree = work / m.name
    shutil.copytree(clean, tree)
    apply(tree, m)
    check_imports(tree)
    broken: list[str] = []
    try:
        while True:
            deselect = [a for n in broken for a in ("--deselect", n)]
            rc, out = pytest(tree, m.tests, timeout, extra=deselect)
            also = f" (deselected, failing without it too: {', '.join(broken)})" if broken else ""
            if rc is None:
                return False, f"**timed out** after {timeout:g} s{also}"
            if rc == 0:
                return False, f"**survived**{also}"
            node = first_failure(out)
            if rc not in (1, 2) or node is None:  # 3 internal error, 4 usage, 5 none collected
                tail = "\n".join(out.strip().splitlines()[-5:])
                return False, f"**pytest exit {rc}, no failing test**: {tail!r}{also}"
            # the same test without the mutation must pass: the failure is the mutation's doing
            if not fails_without_mutation(clean, node, timeout):
                return True, f"`{node}`{also}"
            broken.append(node)
            if len(broken) > retries or "::" not in node:  # a whole file cannot be deselected
                return False, f"**fails without the mutation too**: {', '.join(broken)}"
    finally:
        shutil.rmtree(tree, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", action="append", metavar="NAME", default=[],
                    help="run this mutation only (repeatable)")
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    ap.add_argument("--timeout", type=float, default=900.0, metavar="S",
                    help="seconds one mutation's test run may take (default 900)")
    args = ap.parse_args(argv)

    names = [m.name for m in MUTATIONS]
    unknown = [n for n in args.only if n not in names]
    if unknown:
        ap.error(f"unknown mutation {', '.join(unknown)} (choose from {', '.join(names)})")
    chosen = [m for m in MUTATIONS if not args.only or m.name in args.only]
    if args.list:
        print("| mutation | file | what | tests |")
        print("|---|---|---|---|")
        for m in chosen:
            print(f"| {m.name} | {m.files} | {m.what} | {' '.join(m.tests)} |")
        return 0

    try:
        root = repo_root()
        with tempfile.TemporaryDirectory(prefix="jaxquad-mutations-") as tmp:
            clean = Path(tmp) / "clean"
            clean.mkdir()
            snapshot(root, clean)
            for m in chosen:  # all snippets checked before the first (long) run
                check_edits(clean, m)
            check_imports(clean)
            rows, survivors = [], 0
            start = time.monotonic()
            for m in chosen:
                t0 = time.monotonic()
                print(f"{m.name}: {' '.join(m.tests)} ...", file=sys.stderr, flush=True)
                caught, said = run_one(clean, Path(tmp), m, args.timeout)
                survivors += not caught
                rows.append(f"| {m.name} | {m.files} | {said} |")
                print(f"{m.name}: {said} ({time.monotonic() - t0:.0f} s)", file=sys.stderr,
                      flush=True)
    except SetupError as e:
        print(f"mutations: error: {e}", file=sys.stderr)
        return 2
    print("| mutation | file | caught by |")
    print("|---|---|---|")
    print("\n".join(rows))
    print(f"\n{len(chosen) - survivors} of {len(chosen)} caught in "
          f"{time.monotonic() - start:.0f} s", file=sys.stderr)
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
