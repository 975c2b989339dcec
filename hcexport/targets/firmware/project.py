"""A firmware project for one board, rendered in memory (``hcexport firmware``).

    checked C (NAME.h, hc_runtime.h, NAME_selftest.h)  --Project.files-->  {main.c, NAME_vectors.h,
    + board + -Os                                                          Makefile, link.ld, README.md,
                                                                           the board's start-up,
                                                                           hc_measure.[ch], the checked C}
    what the firmware prints  --parse_output-->  self-test, CRC, stack, instructions per step

Every generated file comes from one template of templates/firmware/ (main.c.j2, vectors.h.j2,
Makefile.j2, README.md.j2, the board's link*.ld.j2); the hand-written C (the board's start-up:
startup.c on Cortex-M, startup_riscv.c, startup_aarch64.c; hc_measure.c and .h) is copied from
c_runtime/firmware/; the controller's headers are the bytes hcexport.trusted
checked, never re-read from the artifact folder. The compiler and warning flags are
targets.firmware.build's, so the project builds as the tests build firmware.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from hcexport import __version__, resources
from hcexport.errors import BadInput
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.targets.c.generate import render_template
from hcexport.targets.c.names import FMA_RUNTIME_HEADER, RUNTIME_HEADERS, CNames, comment_text
from hcexport.targets.firmware import boards, build
from hcexport.targets.firmware.boards import Board

OPT_LEVELS = ("-O0", "-O1", "-O2", "-O3", "-Os", "-Oz", "-Og")
VECTORS_N = 1000
"""Observations timed besides the self-test vectors."""
VECTORS_SEED = 0
HAND_WRITTEN = ("startup.c", "hc_measure.c", "hc_measure.h")
"""Copied from c_runtime/firmware/ (a Cortex-M project; hand_written(board) for any board)."""
GENERATED = ("main.c", "link.ld", "Makefile", "README.md")
ELF, BASELINE_ELF = "firmware.elf", "baseline.elf"
INT8_RUNTIME_HEADER = "hc_runtime_q.h"
STEPS_NOT_VECTORS = ("overhead", "selftest", "all", "act_q")
"""The steps lines that are not NAME_act over the timed observations."""
UNIT = "emulated instructions (QEMU -icount), not cycles"


def hand_written(board: Board) -> tuple[str, ...]:
    """The files a project for ``board`` copies from c_runtime/firmware/."""
    return (board.toolchain.startup, "hc_measure.c", "hc_measure.h")


def check_opt(opt: str) -> str:
    if opt not in OPT_LEVELS:
        raise BadInput(f"--opt is {opt!r}; expected one of {', '.join(OPT_LEVELS)}")
    return opt


def timing_observations(policy: PiecewiseLinearPolicy, n: int = VECTORS_N,
                        seed: int = VECTORS_SEED) -> tuple[np.ndarray, str, str]:
    """(float32 [n, obs_dim], label, description): uniform inside the training ranges when the
    policy has them (every draw, cast to float32, stays inside [min, max], whose ends are
    float32), else standard normal times 2."""
    rng = np.random.default_rng(seed)
    r = policy.ranges
    if r is not None:
        lo, hi = np.asarray(r.min, np.float64), np.asarray(r.max, np.float64)
        obs = np.clip(rng.uniform(lo, hi, size=(n, policy.obs_dim)).astype(np.float32),
                      lo.astype(np.float32), hi.astype(np.float32))
        return obs, "in_range", (f"uniform inside the training ranges (source {r.source}, {r.count} observations), "
                                 f"numpy default_rng({seed})")
    obs = (2.0 * rng.standard_normal((n, policy.obs_dim))).astype(np.float32)
    return obs, "random", f"standard normal x 2: the policy has no training ranges; numpy default_rng({seed})"


def _text(text: str) -> str:
    """Text for a comment or the README: printable ASCII, no comment terminators."""
    return comment_text(text, 400)


@dataclass(frozen=True)
class Project:
    """What one project holds, before it is written."""

    policy: PiecewiseLinearPolicy
    headers: dict[str, bytes]
    """The checked C: NAME.h, hc_runtime.h, NAME_selftest.h."""
    name: str
    board: Board
    opt: str = "-Os"
    command: str = ""
    """The hcexport command line that wrote it (for the README)."""
    int8: bool = False
    """A --precision int8 artifact: NAME.h (the fixed-point header), hc_runtime_q.h and its
    NAME_selftest.h (the integer bits); the firmware runs the self-test and the CRC as for
    float32, and times NAME_act_q too."""

    def __post_init__(self) -> None:
        check_opt(self.opt)
        if FMA_RUNTIME_HEADER in self.headers:
            boards.check_fma(self.board, f"{self.name}.h")
        missing = [h for h in self.header_names if h not in self.headers]
        if missing:
            raise BadInput(f"the artifact holds no {', '.join(missing)}; compile it with --target c")
        ours = [*HAND_WRITTEN, *hand_written(self.board), *GENERATED]
        clash = sorted(set(ours) & {*self.header_names, self.vectors_header})
        if clash:
            raise BadInput(f"C name {self.name!r} makes {clash[0]}, a file the firmware project holds already; "
                           "recompile the artifact with another --name")

    @property
    def names(self) -> CNames:
        return CNames(self.name)

    @property
    def header_names(self) -> tuple[str, ...]:
        if self.int8:
            return (self.names.header, INT8_RUNTIME_HEADER, self.names.selftest_header)
        fused = (FMA_RUNTIME_HEADER,) if FMA_RUNTIME_HEADER in self.headers else ()  # compile --fma
        return (self.names.header, *RUNTIME_HEADERS, *fused, self.names.selftest_header)

    @property
    def vectors_header(self) -> str:
        return f"{self.name}_vectors.h"

    def qemu_command(self, elf: str = ELF) -> list[str]:
        """The command the README gives (tool names, not paths)."""
        return [self.board.toolchain.qemu, *build.qemu_args(self.board), "-kernel", elf]

    def _context(self) -> dict:
        obs, label, source = timing_observations(self.policy)
        return {"name": self.name, "NAME": self.names.macro, "board": self.board, "version": __version__,
                "opt": self.opt, "vectors_label": label, "vectors_source": _text(source), "rows": obs.tolist(),
                "n": len(obs), "int8": self.int8}

    @property
    def device_header(self) -> str:
        return f"{self.name}_device.h"

    def device_text(self, report: dict) -> str:
        """NAME_device.h: the figures of a --run report as macros, for the firmware to include."""
        steps = report["steps"]
        key = next((k for k in steps if k not in STEPS_NOT_VECTORS), None)
        empty = {"n": 0, "min": 0, "median": 0, "max": 0}
        chosen = steps.get(key) or empty
        return render_template(
            "firmware/device.h.j2", name=self.name, NAME=self.names.macro, board=self.board, opt=self.opt,
            command=_text(self.command or f"hcexport firmware ARTIFACT --board {self.board.name} --run"),
            toolchain=_text(report["toolchain"]), qemu_version=_text(report["qemu"]), timer=self.board.timer_name,
            libc=self.board.toolchain.libc,
            insns_per_tick=f"{self.board.insns_per_tick:g}", flash=report["flash"]["controller"],
            ram=report["ram"]["controller"], stack=report["stack_bytes"], steps=chosen,
            steps_what="drawn inside the training ranges" if key == "in_range" else "drawn at random (no ranges)",
            selftest_failed=report["selftest"]["failed"], int8=self.int8,
            steps_q=steps.get("act_q") or empty)

    def files(self, figures: list[tuple[str, str]] | None = None, toolchain: str = "",
              qemu_version: str = "") -> dict[str, bytes]:
        """{file name: bytes} of the whole project; ``figures`` (what, figure) go into the README."""
        ctx = self._context()
        b = self.board
        t = b.toolchain
        sources = ["main.c", t.startup, "hc_measure.c"]
        headers = [*self.header_names, self.vectors_header, "hc_measure.h"]
        text = {
            "main.c": render_template("firmware/main.c.j2", **ctx),
            self.vectors_header: render_template("firmware/vectors.h.j2", **ctx),
            "link.ld": build.link_script(b),
            "Makefile": render_template(
                "firmware/Makefile.j2", **ctx, cpu_flags=b.cflags, warnings=build.STRICT_FLAGS,
                c_flags=(*t.c_flags, *build.C_FLAGS), defines=b.timer_defines,
                ld_flags=[*t.project_link_flags, "-nostartfiles", *build.LINK_FLAGS], libs=t.libs, sources=sources,
                headers=headers, qemu_flags=build.qemu_args(b), toolchain=t),
            "README.md": render_template(
                "firmware/README.md.j2", **ctx, task=comment_text(self.policy.env),
                source_sha256=self.policy.source_sha256,
                command=_text(self.command or f"hcexport firmware ARTIFACT --board {b.name} -o DIR --opt {self.opt}"),
                qemu_command=self.qemu_command(), timer=b.timer_name, timer_hz=b.timer_hz,
                insns_per_tick=f"{b.insns_per_tick:g}", checked_headers=self.header_names, figures=figures or [],
                toolchain_tools=t, hand_written=hand_written(b),
                toolchain=_text(toolchain), qemu_version=_text(qemu_version)),
        }
        out = {k: v.encode("ascii") for k, v in text.items()}
        firmware_dir = resources.c_runtime_dir() / "firmware"
        for f in hand_written(b):
            out[f] = (firmware_dir / f).read_bytes()
        for h in self.header_names:
            out[h] = self.headers[h]
        return out


# What main.c.j2 prints, line by line (see its header comment).
_LINES = {
    "selftest": re.compile(r"^selftest: (-?\d+) of (\d+) vectors failed, first (-?\d+)$", re.M),
    "crc32": re.compile(r"^crc32: (0x[0-9a-f]{8}), expected (0x[0-9a-f]{8})$", re.M),
    "stack": re.compile(r"^stack: one step (\d+) bytes$", re.M),
    "timer": re.compile(r"^timer: ([^,\n]+), (\d+) Hz, (\d+) milli-instructions per tick", re.M),
    "result": re.compile(r"^firmware: (pass|FAIL)$", re.M),
}
_STEPS = re.compile(r"^steps (\w+): n (\d+), min (\d+), median (\d+), max (\d+)$", re.M)


def parse_output(text: str) -> dict:
    """The figures of what the firmware printed; a line it did not print is absent."""
    found: dict = {}
    if m := _LINES["selftest"].search(text):
        found["selftest"] = {"failed": int(m.group(1)), "vectors": int(m.group(2)),
                             "first_failure": int(m.group(3)) if int(m.group(1)) else None}
    if m := _LINES["crc32"].search(text):
        found["crc32"] = {"computed": m.group(1), "expected": m.group(2), "match": m.group(1) == m.group(2)}
    if m := _LINES["stack"].search(text):
        found["stack_bytes"] = int(m.group(1))
    if m := _LINES["timer"].search(text):
        found["timer"] = {"name": m.group(1), "hz": int(m.group(2)), "insns_per_tick": int(m.group(3)) / 1000}
    steps = {m.group(1): dict(zip(("n", "min", "median", "max"), map(int, m.groups()[1:])))
             for m in _STEPS.finditer(text)}
    if steps:
        found["steps"] = steps
    if m := _LINES["result"].search(text):
        found["pass"] = m.group(1) == "pass"
    return found
