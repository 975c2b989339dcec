"""How long processor-in-the-loop verify takes, and where its wall time goes.

    .venv/bin/python benchmarks/bench_pil.py [--boards mps2-an386,microbit] [--episodes 10] [--no-baseline]

For each board, the full `hcexport verify --env cartpole_swingup --backends torch,pil:BOARD`
(the bundled controller, ready artifact, 10 episodes of 1,000 steps: every episode step sends
an act and a logits frame in open loop and an act frame in closed loop, then the probes and the
forced sub-policies), timed as a whole and by stage, with the PIL backend's own accounts: frames
sent, wall time per frame by type, QEMU start, firmware and host C builds. Then, on a fresh
board from the same ELF, 2,000 steps split the wall time of one act frame into

* frame I/O: an empty ping frame and its answer (Python framing, the pipes, the semihosting
  traps), and
* the emulated step: act frame minus ping, with -icount shift=0 (as verify runs it) and without
  (what counting instructions costs);

then times the same observations as one batch (WINDOW frames in flight, as verify's open loop
sends an episode). It prints the bit-identity figure and the emulated instructions per step.
The baseline is verify with `torch,c` on the same episodes: what the run costs without the board.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
ENV = "cartpole_swingup"


def timed_verify(art: Path, backends: tuple[str, ...], episodes: int) -> tuple[float, dict]:
    from hcexport.commands.verify.run import VerifyOptions, run

    t0 = time.perf_counter()
    report = run(VerifyOptions(env=ENV, episodes=episodes, backends=backends, artifact=art)).report
    return time.perf_counter() - t0, report


def split(art: Path, board: str, steps: int, workdir: Path) -> dict[str, float]:
    """Median wall seconds of a ping and of an act frame, with and without -icount."""
    from hcexport import trusted
    from hcexport.targets.firmware import pil

    checked = trusted.open_artifact(art)
    obs = np.random.default_rng(0).standard_normal((steps, checked.policy.obs_dim)).astype(np.float32)
    out: dict[str, float] = {}
    b = trusted.make_backend(f"pil:{board}", checked, workdir)
    assert isinstance(b, pil.PilPolicy)
    with b:
        for icount in (True, False):
            with pil.PilPolicy(b.board, b.elf, b.host, b.obs_dim, b.act_dim, b.num_subpolicies, workdir,
                               icount=icount) as fresh:
                fresh.ping()
                pings = [fresh.ping() for _ in range(steps // 4)]
                acts = []
                for row in obs:
                    t = time.perf_counter()
                    fresh.act(row[None])
                    acts.append(time.perf_counter() - t)
                t = time.perf_counter()
                fresh.act(obs)
                batch = (time.perf_counter() - t) / len(obs)
                tag = "icount" if icount else "no_icount"
                out[f"ping_{tag}"] = float(np.median(pings))
                out[f"act_{tag}"] = float(np.median(acts))
                out[f"batch_{tag}"] = batch
    return out


def main() -> None:
    from hcexport.commands.compile import compile_file
    from hcexport.commands.verify.run import default_model
    from hcexport.targets.firmware.pil import WINDOW

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--boards", default="mps2-an386,microbit")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--split-steps", type=int, default=2000, help="steps of the per-frame split")
    p.add_argument("--no-baseline", action="store_true", help="skip verify with torch,c")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        art = Path(tmp) / "art"
        compile_file(default_model(ENV), art)
        if not args.no_baseline:
            t, r = timed_verify(art, ("torch", "c"), args.episodes)
            print(f"baseline: verify {ENV} --backends torch,c, {args.episodes} episodes, {r['steps']} steps: "
                  f"{t:.1f} s (passed: {r['passed']}); stages (s): "
                  + ", ".join(f"{k} {v:.2f}" for k, v in r["seconds"].items()))
        for board in args.boards.split(","):
            name = f"pil:{board}"
            t, r = timed_verify(art, ("torch", name), args.episodes)
            b = r["backends"][name]
            pr = b["pil"]
            w, ins, bi = pr["wall"], pr["instructions_per_step"], pr["bit_identity"]
            per = w["us_per_frame_by_type"]
            steps = r["steps"]
            print(f"\n{name} ({pr['core']}): verify {ENV} --backends torch,{name}, {args.episodes} episodes, "
                  f"{steps} steps: {t:.1f} s (passed: {r['passed']}); stages (s): "
                  + ", ".join(f"{k} {v:.2f}" for k, v in r["seconds"].items()))
            ep = [bi["by_phase"][k] for k in ("open_loop", "closed_loop")]
            print(f"  bit-identity: {sum(v['identical'] for v in ep)} of {sum(v['steps'] for v in ep)} episode steps "
                  "bit-identical to the host C ("
                  + "; ".join(f"{k.replace('_', ' ')} {v['identical']} of {v['steps']}" for k, v in bi["by_phase"].items())
                  + f"); tables CRC-32 {'as generated' if pr['tables_crc32']['ok'] else 'DIFFERS'}")
            print(f"  emulated instructions per step (hc_policy_act, -icount): min {ins['min']:,}, median "
                  f"{ins['median']:,.0f}, max {ins['max']:,} over {ins['steps']} steps (resolution {ins['resolution']:g})")
            print(f"  PIL wall: {w['frames']} frames in {w['exchange_s']:.1f} s ({w['exchange_us_per_frame']} µs a frame; "
                  + ", ".join(f"{k} {v} µs" for k, v in w["us_per_frame_by_type"].items())
                  + f"); per episode step (act + logits open loop, act closed loop) "
                  f"{2 * per['A'] + per['L']:.0f} µs; "
                  f"qemu start {w['qemu_start_s']:.3f} s, firmware build {w['firmware_build_s']:.2f} s, "
                  f"host C build {w['host_build_s']:.2f} s; the rest of verify {t - w['exchange_s']:.1f} s")
            s = split(art, board, args.split_steps, Path(tmp) / f"split-{board}")
            io, step = s["ping_icount"], s["act_icount"] - s["ping_icount"]
            print(f"  one act frame alone (closed loop), median of {args.split_steps}: {1e6 * s['act_icount']:.0f} µs = "
                  f"frame I/O (ping) {1e6 * io:.0f} µs + emulated step {1e6 * step:.0f} µs; in a batch ({WINDOW} in "
                  f"flight, open loop) {1e6 * s['batch_icount']:.0f} µs a frame; without -icount "
                  f"{1e6 * (s['act_no_icount'] - s['ping_no_icount']):.0f} µs emulated step, "
                  f"{1e6 * s['batch_no_icount']:.0f} µs a frame in a batch (but no instruction counts)")


if __name__ == "__main__":
    main()
