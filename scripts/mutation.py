"""Mutation testing of the trust path (issue 26): one command, module by module, each with its own tests.

    python scripts/mutation.py                       # every module in MODULES and the C runtime
    python scripts/mutation.py --only trusted --only c_runtime/hc_runtime_q.h
    python scripts/mutation.py --out mutation.md --jobs 2

It never touches the checkout it is started from: it makes a linked git worktree of HEAD in a
temporary folder (``--checkout DIR`` uses an existing linked worktree instead; the main working tree
is refused), runs there, and removes it at the end.

Python: mutmut (a dev dependency) mutates one module at a time (``MODULES``: module -> its tests,
and the mutant-name patterns it is scoped to, where a module is larger than its trust path). mutmut
forks one process per mutant from a warmed-up pytest and runs only the tests that reach the mutated
function; pytest-xdist is off; numpy's and torch's thread pools are held to one thread, as forked
children of a threaded pool hang. String mutants (the wording of messages) are switched off: the
table is about decisions, not wording.

C: scripts/c_mutator.py makes comparison flips, off-by-one loop bounds, moved rounding constants and
dropped non-finite guards in c_runtime/hc_runtime.h and hc_runtime_q.h; each mutant is written into
a copy of the checkout in a temporary folder, where ``C_TESTS`` (the C unit tests and the bit-identity
tests) run against it, stopping at the first failure.

Every survivor is listed with its diff. One that is equivalent (no test can tell it from the original,
or it changes nothing that the trust path claims) is recorded by hand in scripts/mutation_equivalent.json,
{key: reason}, where key is the survivor's "module:hash of its diff" printed in the table; the table then
marks it equivalent with that reason. A survivor not in that file is a test to write.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import c_mutator  # noqa: E402

HERE = Path(__file__).resolve().parent
EQUIVALENT = HERE / "mutation_equivalent.json"
NEW = "tests/test_trust_mutants.py"


@dataclass(frozen=True)
class Target:
    module: str
    tests: tuple[str, ...]
    """pytest arguments: files, node ids, -k expressions."""
    scope: tuple[str, ...] = ()
    """mutmut mutant-name patterns (fnmatch) the run is limited to; empty: the whole module."""


MODULES: dict[str, Target] = {t.module: t for t in (
    Target("hcexport/trusted.py", ("tests/test_trusted.py", "tests/test_trusted_paths.py", NEW,
                                   "-k", "not walker and not radius and not margin")),
    Target("hcexport/formats/artifact.py", ("tests/test_artifact.py", "tests/test_artifact_differences.py", NEW,
                                            "-k", "not walker and not radius and not margin"),
           ("*.x_differences__*", "*.x_tree_differences__*", "*.x__same_bits__*", "*.x__first_bit_difference__*",
            "*.x_policies_identical__*", "*.x__read_files__*", "*.x__check_name__*")),
    Target("hcexport/commands/verify/compare.py", ("tests/test_compare_fold.py", "tests/test_bit_identity.py", NEW)),
    Target("hcexport/analysis/reach.py",
           (NEW, "tests/test_reach_units.py", "tests/test_prove.py::test_planted_dominated_subpolicy_is_unreachable",
            "tests/test_prove.py::test_identical_rows_are_boundary_only",
            "tests/test_prove.py::test_planted_corner_subpolicy_is_found_by_branch_and_bound",
            "tests/test_prove.py::test_time_limit_gives_unknown_never_unreachable", "-k",
            "margin or unreachable or boundary or rounding or certified or witness or decide or shared or corner "
            "or time_limit or branch_and_bound or children or two_sub or sound_bound or root"),
           ("*.x_decide__*", "*.x_rounding_delta__*", "*.x_margins__*", "*.x_certified__*",
            "*Search*try_witness__*", "*Search*branch_and_bound__*")),
    Target("hcexport/analysis/radii.py", (NEW, "tests/test_radii_units.py",
                                          "tests/test_prove.py::test_certified_radii_are_sound_and_below_the_attack",
                                          "-k", "radius or radii or bisection or chunk or float64 or sub_policy or summary"),
           ("*.x_certified_radii__*", "*.x__holds__*", "*.x__lower_margin__*", "*Radii*summary__*")),
    Target("hcexport/quant/scheme.py",
           (NEW, "tests/test_quant.py::test_primitives_are_gemmlowps_in_numpy_and_c",
            "tests/test_quant.py::test_tanh_table_accuracy_and_c", "-k", "half_step or gemmlowp or tanh or primitives"),
           ("*.x_saturating_rounding_doubling_high_mul__*", "*.x_rounding_divide_by_pot__*", "*.x__trunc_div_pow2__*",
            "*.x_requantize__*", "*.x_tanh_q15__*", "*.x_quantize32__*")),
    Target("hcexport/analysis/bounds.py",
           ("tests/test_prove.py::test_crown_bounds_hold_on_random_boxes", "tests/test_prove.py::test_a_wrong_bound_is_caught",
            "tests/test_prove.py::test_planted_dominated_subpolicy_is_unreachable",
            "tests/test_prove.py::test_identical_rows_are_boundary_only", NEW, "-k", "margin or unreachable or boundary "
            "or crown or bound")),
    Target("hcexport/analysis/exact.py", ("tests/test_exact.py", "-k", "not bundled_cartpole")),
    Target("hcexport/analysis/domain.py",
           ("tests/test_prove.py::test_circles_are_found_by_experiment", "tests/test_prove.py::test_the_circle_matters",
            "tests/test_prove.py::test_arc_polygons_hold_their_arc",
            "tests/test_prove.py::test_a_box_that_misses_the_circle_is_refused",
            "tests/test_prove.py::test_arc_polygons_hold_the_band_that_counts_as_physical",
            "tests/test_prove.py::test_grown_domains_hold_the_box_and_keep_cosines_physical",
            "tests/test_prove.py::test_crown_bounds_hold_on_random_boxes", NEW, "-k", "margin or circle or arc or box or grown "
            "or crown or branch")),
    Target("hcexport/analysis/tree_reach.py",
           ("tests/test_distill.py::test_tree_reachability_is_exact_over_the_circle",
            "tests/test_prove.py::test_a_tree_gate_widening_is_exact_and_bracketed",
            "tests/test_distill.py::test_numpy_onnx_and_c_agree_exactly_at_every_threshold")),
    Target("hcexport/targets/firmware/pil.py", ("tests/test_pil.py", "-k", "damaged_answer or hello or calibration"),
           ("*.x_encode_frame__*", "*.x_decode_frame__*", "*Hello*problem__*")),
)}

NOT_PLANTS = "not reversed and not planted and not control"
"""C runs leave out the tests that plant a fault by text: a mutant that removes their search text
fails them without any behaviour having been checked (faults.PlantNotApplied)."""
C_TESTS: dict[str, tuple[str, ...]] = {
    "c_runtime/hc_runtime.h": (
        "tests/test_c_runtime.py::test_runtime_unit_tests[gcc--O2]", "tests/test_range_guard.py",
        "tests/test_c_build.py", "-k", f"({NOT_PLANTS}) and (unit_tests or guard or tie or nan or nonfinite)"),
    "c_runtime/hc_runtime_q.h": (
        "tests/test_quant.py::test_primitives_are_gemmlowps_in_numpy_and_c",
        "tests/test_quant.py::test_tanh_table_accuracy_and_c", NEW, "tests/test_int8_dsp.py",
        "-k", f"({NOT_PLANTS}) and (primitives or tanh or half_step or gemmlowp or int8 or layer_kernels or dsp_path)"),
}
C_TIMEOUT_S = 300
PYTEST = ("-p", "no:xdist", "-p", "no:cacheprovider", "-o", "addopts=", "-q")
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@dataclass
class Row:
    module: str
    mutants: int = 0
    killed: int = 0
    survived: list[tuple[str, str]] = field(default_factory=list)
    """(key, diff) of every survivor (a mutant no test reached counts as one)."""
    timed_out: int = 0
    seconds: float = 0.0


def diff_key(module: str, diff: str) -> str:
    """module:sha1 of the diff's -/+ lines (not its line numbers, which move with unrelated edits)."""
    body = "\n".join(ln for ln in diff.splitlines() if ln[:1] in "+-" and not ln.startswith(("+++", "---")))
    return f"{module}:{hashlib.sha1(body.encode()).hexdigest()[:10]}"


def run(cmd: list[str], cwd: Path, timeout: float | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **ONE_THREAD, **(env or {})})


def _cfg_list(items: tuple[str, ...] | list[str]) -> str:
    return "".join(f"\n    {x}" for x in items)


def mutmut_module(checkout: Path, target: Target, jobs: int) -> Row:
    slug = re.sub(r"\W", "_", target.module.removesuffix(".py"))
    cfg = (f"[mutmut]\nsource_paths = hcexport\nonly_mutate = {target.module}\n"
           f"also_copy ={_cfg_list(['templates', 'c_runtime', 'examples', 'scripts'])}\n"
           f"mutants_dir = mutants/{slug}\n"
           f"pytest_add_cli_args ={_cfg_list(PYTEST)}\n"
           f"pytest_add_cli_args_test_selection ={_cfg_list(target.tests)}\n"
           "disable_mutation_types =\n    string.wrap\n    string.upper\n    string.lower\n    string.method.swap\n"
           "use_git_change_detection = false\ntimeout_constant = 60\ntimeout_multiplier = 20\n")
    (checkout / "setup.cfg").write_text(cfg)
    shutil.rmtree(checkout / "mutants" / slug, ignore_errors=True)
    mutmut = str(Path(sys.executable).with_name("mutmut"))
    t0 = time.monotonic()
    proc = run([mutmut, "run", "--max-children", str(jobs), *target.scope], checkout)
    row = Row(target.module, seconds=time.monotonic() - t0)
    if proc.returncode != 0:
        raise SystemExit(f"mutmut failed on {target.module} (exit {proc.returncode}):\n"
                         f"{proc.stdout[-3000:]}{proc.stderr[-3000:]}")
    results = run([mutmut, "results", "--all", "true"], checkout).stdout
    scope = [re.compile(_fn(p)) for p in target.scope]
    for line in results.splitlines():
        m = re.match(r"\s*(\S+): (.+)$", line)
        if not m or (scope and not any(s.fullmatch(m.group(1)) for s in scope)):
            continue
        name, status = m.group(1), m.group(2).strip()
        if status in ("not checked", "skipped"):
            continue
        row.mutants += 1
        if status == "killed":
            row.killed += 1
        elif status == "timeout":
            row.timed_out += 1
        else:  # survived, no tests, suspicious, segfault...
            diff = run([mutmut, "show", name], checkout).stdout
            row.survived.append((diff_key(target.module, diff), f"[{status}] {name}\n{_short(diff)}"))
    (checkout / "setup.cfg").unlink()
    return row


def _fn(pattern: str) -> str:
    import fnmatch

    return fnmatch.translate(pattern)


def _short(diff: str) -> str:
    lines = [ln for ln in diff.splitlines() if ln[:1] in "+-" and not ln.startswith(("+++", "---"))]
    return "\n".join(lines[:6])


def copy_checkout(checkout: Path, into: Path) -> Path:
    dest = into / "tree"
    for part in ("hcexport", "tests", "c_runtime", "templates", "examples", "scripts"):
        shutil.copytree(checkout / part, dest / part, ignore=shutil.ignore_patterns("__pycache__", "mutants"))
    for f in ("pyproject.toml", "mkdocs.yml"):
        shutil.copy2(checkout / f, dest / f)
    return dest


def c_header(checkout: Path, header: str) -> Row:
    row = Row(header)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="hcx-cmut-") as tmp:
        tree = copy_checkout(checkout, Path(tmp))
        original = (tree / header).read_text(encoding="ascii")
        seen: dict[str, int] = {}
        for mu in c_mutator.mutants(header, original):
            n = seen[mu.key] = seen.get(mu.key, 0) + 1
            key = f"{mu.key}#{n}"
            (tree / header).write_text(mu.apply(original), encoding="ascii")
            row.mutants += 1
            try:
                proc = run([sys.executable, "-m", "pytest", *PYTEST, "-x", *C_TESTS[header]], tree, timeout=C_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                row.timed_out += 1
                continue
            finally:
                (tree / header).write_text(original, encoding="ascii")
            if proc.returncode == 1:
                row.killed += 1
            elif proc.returncode == 0:
                row.survived.append((key, mu.diff()))
            else:
                raise SystemExit(f"the C tests could not run for {key} (exit {proc.returncode}):\n{proc.stdout[-2000:]}")
    row.seconds = time.monotonic() - t0
    return row


def table(rows: list[Row], equivalent: dict[str, str], command: str, seconds: float) -> str:
    out = ["| module | mutants | killed | survived | timed out | equivalent | not equivalent |",
           "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        eq = sum(k in equivalent for k, _ in r.survived)
        out.append(f"| `{r.module}` | {r.mutants} | {r.killed} | {len(r.survived)} | {r.timed_out} | {eq} | "
                   f"{len(r.survived) - eq} |")
    each = ", ".join(f"{r.module.rsplit('/', 1)[-1]} {r.seconds / 60:.1f}" for r in rows)
    out += ["", f"Command: `{command}`; wall time {seconds / 60:.1f} min ({each} min).", ""]
    survivors = [(k, d) for r in rows for k, d in r.survived]
    if survivors:
        out += ["Survivors (equivalent ones with the reason recorded in scripts/mutation_equivalent.json):", ""]
        for k, d in survivors:
            reason = equivalent.get(k)
            out.append(f"- `{k}` " + (f"equivalent: {reason}" if reason else "**not equivalent: a test to write**"))
            out += ["", "  ```diff", *("  " + ln for ln in d.splitlines()), "  ```", ""]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", action="append", default=[], help="a module (or its last part) or a C header; repeatable")
    ap.add_argument("--checkout", type=Path, help="an existing linked git worktree to run in (never the main one)")
    ap.add_argument("--out", type=Path, default=Path("mutation.md"), help="the markdown table (default mutation.md)")
    ap.add_argument("--jobs", type=int, default=2, help="mutants run at once by mutmut (default 2)")
    args = ap.parse_args(argv)
    repo = Path(run(["git", "rev-parse", "--show-toplevel"], HERE).stdout.strip())
    targets = [m for m in MODULES.values()] + list(C_TESTS)
    if args.only:
        targets = [t for t in targets if any((t if isinstance(t, str) else t.module).endswith(o)
                                             or (t if isinstance(t, str) else t.module).endswith(f"{o}.py")
                                             for o in args.only)]
        if not targets:
            raise SystemExit(f"--only {args.only}: none of {list(MODULES) + list(C_TESTS)}")
    made = None
    checkout = args.checkout
    if checkout is None:
        made = Path(tempfile.mkdtemp(prefix="hcx-mutation-")) / "wt"
        subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", str(made), "HEAD"], check=True,
                       capture_output=True)
        checkout = made
    checkout = checkout.resolve()
    git_dir = run(["git", "rev-parse", "--absolute-git-dir"], checkout).stdout.strip()
    common = run(["git", "rev-parse", "--path-format=absolute", "--git-common-dir"], checkout).stdout.strip()
    if git_dir == common:
        raise SystemExit(f"{checkout} is a repository's main working tree; mutation runs only in a linked worktree "
                         "(git worktree add), never where people work")
    t0 = time.monotonic()
    rows: list[Row] = []
    equivalent = json.loads(EQUIVALENT.read_text()) if EQUIVALENT.exists() else {}
    equivalent = {k: v for k, v in equivalent.items() if not k.startswith("_")}
    command = "python scripts/mutation.py" + "".join(f" --only {o}" for o in args.only)
    try:
        for t in targets:
            print(f"mutating {t if isinstance(t, str) else t.module} ...", flush=True)
            rows.append(c_header(checkout, t) if isinstance(t, str) else mutmut_module(checkout, t, args.jobs))
            r = rows[-1]
            print(f"  {r.mutants} mutants, {r.killed} killed, {len(r.survived)} survived, {r.timed_out} timed out "
                  f"({r.seconds:.0f} s)", flush=True)
            args.out.write_text(table(rows, equivalent, command, time.monotonic() - t0))  # so far
    finally:
        if made is not None:
            subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(made)], capture_output=True)
    text = table(rows, equivalent, command, time.monotonic() - t0)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
