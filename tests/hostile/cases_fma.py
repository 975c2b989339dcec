"""`compile --fma` used where it cannot hold (issue 28, the FMA-defined float variant).

An --fma header's bits are the fused ones, which only a hardware FMA gives at speed: `firmware`
and `verify --backends pil:BOARD` refuse it for a board without one (Cortex-M0, M3, rv32imac), exit 2 and one line naming the
board, before anything is written or built. --fma is the float32 C's: with --precision int8 or
--target onnx it is refused (exit 2). A manifest whose "c.fma" is not true or false is a
tampered artifact (exit 1). The runs on the FMA boards are tests/test_fma.py's.
"""

from __future__ import annotations

import json

from cases import Case, compile_argv, verify_argv


def _fma_art(e):
    from hcexport.commands.compile import compile_file

    p = e.tmp / "fma"
    compile_file(e.good_art, p, fma=True)
    return p


def _fw(board: str):
    return lambda e: ["firmware", str(_fma_art(e)), "--board", board, "-o", str(e.out)]


def _pil(board: str):
    return lambda e: [*verify_argv(e, e.ckpt(), _fma_art(e)), "--backends", f"torch,c,pil:{board}"]


def _compile(*extra):
    return lambda e: [*compile_argv(e, e.art()), "--fma", *extra]


def _tampered(e):
    p = _fma_art(e)
    m = json.loads((p / "manifest.json").read_text())
    m["c"]["fma"] = "yes"
    (p / "manifest.json").write_text(json.dumps(m, indent=2))
    return ["firmware", str(p), "--board", "mps2-an386", "-o", str(e.out)]


def cases() -> list[Case]:
    no_fma = r"hc_policy\.h was compiled with --fma, and {} \({}\) has no hardware fused multiply-add"
    rows = [
        ("firmware-microbit", _fw("microbit"), 2, no_fma.format("microbit", "cortex-m0")),
        ("firmware-mps2-an385", _fw("mps2-an385"), 2, no_fma.format("mps2-an385", "cortex-m3")),
        ("firmware-sifive-e", _fw("sifive-e"), 2, no_fma.format("sifive-e", "rv32imac")),
        ("verify-pil-sifive-e", _pil("sifive-e"), 2, no_fma.format("sifive-e", "rv32imac")),
        ("verify-pil-microbit", _pil("microbit"), 2, no_fma.format("microbit", "cortex-m0")),
        ("compile-int8", _compile("--precision", "int8"), 2, r"--fma fuses the float32 C's multiply-adds"),
        ("compile-onnx", _compile("--target", "onnx"), 2, r"--fma fuses the float32 C's multiply-adds"),
        ("manifest-c-fma-not-a-bool", _tampered, 1, r"'c\.fma' is 'yes'; expected true or false"),
    ]
    return [Case(f"fma-{name}", build, rc, says) for name, build, rc, says in rows]
