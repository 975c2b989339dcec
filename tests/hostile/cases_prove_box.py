"""`prove --box` forms beyond a file (issue 31): episodes:N[:SEED] and union:BOX,...

Each bad form is refused before anything runs (no episode, no proof): exit 2, one stderr line
naming the part that was wrong. The good forms are tests/test_prove.py's.
"""

from __future__ import annotations

from cases import Case, Env, prove_argv


def _box(spec: str, files: dict[str, str] | None = None):
    def build(e: Env) -> list[str]:
        for name, text in (files or {}).items():
            (e.tmp / name).write_text(text)
        return [*prove_argv(e, e.ckpt()), "--box", spec.replace("TMP", str(e.tmp)), "--episodes", "0"]
    return build


def cases() -> list[Case]:
    n_range = r"expected an integer in 1 \.\. 10000$"
    seed_range = r"expected an integer in 0 \.\. 4294967293$"  # seeds SEED .. SEED + 2 all <= 2^32 - 1
    good_box = "[[-1, 1], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]"
    rows = [
        ("episodes-0", "episodes:0", r"'episodes:0': N is '0', " + n_range),
        ("episodes-negative", "episodes:-1", r"'episodes:-1': N is '-1', " + n_range),
        ("episodes-huge", "episodes:99999999999", r"N is '99999999999', " + n_range),
        ("episodes-5000-digits", "episodes:" + "9" * 5000, r"N is '9{24}', " + n_range),
        ("episodes-not-a-number", "episodes:five", r"N is 'five', " + n_range),
        ("episodes-float", "episodes:2.5", r"N is '2\.5', " + n_range),
        ("episodes-empty", "episodes:", r"N is '', " + n_range),
        ("episodes-bare", "episodes", r"'episodes': expected episodes:N or episodes:N:SEED$"),
        ("episodes-seed-not-a-number", "episodes:3:x", r"'episodes:3:x': SEED is 'x', " + seed_range),
        ("episodes-seed-negative", "episodes:3:-1", r"SEED is '-1', " + seed_range),
        ("episodes-seed-huge", "episodes:3:99999999999", r"SEED is '99999999999', " + seed_range),
        ("episodes-seed-empty", "episodes:3:", r"SEED is '', " + seed_range),
        ("episodes-seed-one-past-the-last", "episodes:3:4294967294", r"SEED is '4294967294', " + seed_range),
        ("episodes-too-many-parts", "episodes:3:0:1", r"expected episodes:N or episodes:N:SEED$"),
        ("unknown-form", "intersection:training,episodes:5",
         r"'intersection:training,episodes:5': unknown form 'intersection'; expected training, episodes:N\[:SEED\], "
         r"union:BOX,\.\.\. or a JSON file$"),
        ("unknown-form-typo", "episode:5", r"unknown form 'episode'"),
        ("union-of-nothing", "union:", r"'union:' names no box; expected union:BOX,BOX,\.\.\."),
        ("union-bare", "union", r"'union' names no box"),
        ("union-of-commas", "union:,,", r"'union:,,' names no box"),
        ("union-empty-item", "union:TMP/b.json,,TMP/b.json", r"box 2 of the union is empty$"),
        ("union-missing-file", "union:TMP/b.json,TMP/missing.json", r"--box '.*/missing\.json': No such file"),
        ("union-nesting-itself", "union:union:TMP/b.json,TMP/b.json",
         r"box 1 of the union, 'union:.*/b\.json', is a union itself; a union is flat \(list every box in one "
         r"union:BOX,BOX,\.\.\.\)$"),
        ("union-nesting-later", "union:TMP/b.json,union:TMP/b.json", r"box 2 of the union, .* is a union itself"),
        ("union-bad-episodes", "union:TMP/b.json,episodes:0", r"'episodes:0': N is '0', " + n_range),
        ("union-bad-file", "union:TMP/b.json,TMP/bad.json", r"--box '.*/bad\.json' is not JSON"),
        ("union-too-many", "union:" + ",".join(["TMP/b.json"] * 65), r"lists 65 boxes, over the limit of 64$"),
    ]
    files = {"b.json": good_box, "bad.json": "[[-1, 1],"}
    return [Case(f"flag-prove-box-{name}", _box(spec, files), 2, says) for name, spec, says in rows]
