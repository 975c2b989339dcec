"""Checkpoints that a reader must refuse by its bounds, not by running out of memory or time
(issue 24: N4, N5, N13).

    N4   reader-stride_zero_tensor-*: a [65536, 65536] tensor with stride [0, 0] over a one-byte
         storage, in evaluation; built as a contiguous copy it took compile to 4.1 GiB (and
         -stride_zero_tensor_768_mib-*, one small enough to be built under tests/test_reader_caps.py's
         3 GiB address-space cap, so that its 512 MiB cap on resident memory is what fails)
    N5   reader-doubling_lists-*: training.shared = L[44], L[i+1] = [L[i], L[i]] (5 kB in the
         file, 2^45 values written out); the plain-data walk hung on its 2^44 paths
    N13  reader-long4_integer-*: a 5000-digit integer (LONG4, which torch refuses), a traceback
         in the manifest encoder; reader-memoize_opcode-*: MEMOIZE, which torch refuses too

and the same bounds from other sides: a 1,599-bit integer torch does read (LONG1), a list that
holds itself, one 100,000-character string referenced 200 times; and a text-protocol string
whose decoding warns (found by benchmarks/fuzz_checkpoint.py): a refusal, never a warning.
"""

from __future__ import annotations

import payloads
from cases import CHECKPOINT_COMMANDS, Case, Env

BUILDERS = {
    "stride_zero_tensor": (payloads.stride_zero_tensor,
                           r"a tensor of size \[65536, 65536\] with stride \[0, 0\] would expand its storage of 1 "
                           r"values; refused$"),
    "stride_zero_tensor_in_actor": (lambda good, out: payloads.stride_zero_tensor(good, out, "actor"),
                                    r"with stride \[0, 0\] would expand its storage of 1 values; refused$"),
    "stride_zero_tensor_768_mib": (lambda good, out: payloads.stride_zero_tensor(good, out, "training", (12288, 16384),
                                                                                 "FloatStorage"),
                                   r"a tensor of size \[12288, 16384\] with stride \[0, 0\] would expand its storage "
                                   r"of 1 values; refused$"),
    "doubling_lists": (payloads.doubling_training,
                       r"training expands to more than 8,000,000 values and characters, counting a value each time "
                       r"it is reached; refused$"),
    "long4_integer": (payloads.long4_integer, r"weights-only unpickler \(Unsupported operand LONG4\)$"),
    "memoize_opcode": (payloads.memoize_opcode, r"weights-only unpickler \(Unsupported operand MEMOIZE\)$"),
    "long1_integer": (payloads.long1_integer, r"an integer of 1599 bits, outside the 64-bit range"),
    "self_containing_list": (payloads.self_containing_list, r"training holds a value that contains itself"),
    "shared_string": (payloads.shared_string, r"evaluation expands to more than 8,000,000 values and characters"),
    "bad_escape_string": (payloads.bad_escape_string,
                          r"has a corrupt pickle \(invalid escape sequence '\\q'\)$"),
}
"""name -> (build(good checkpoint, out path), what the refusal says)."""
EVERY_COMMAND = ("stride_zero_tensor", "doubling_lists", "long4_integer")
"""The audit's three run through every command that reads a checkpoint; the rest through compile and evaluate."""


def cases() -> list[Case]:
    out = []
    for name, (build, says) in BUILDERS.items():
        commands = CHECKPOINT_COMMANDS if name in EVERY_COMMAND else ("compile", "evaluate")
        for command in commands:
            def argv(e: Env, build=build, command=command) -> list[str]:
                return CHECKPOINT_COMMANDS[command](e, build(e.good_ckpt, e.tmp / "bad.pt"))
            out.append(Case(f"reader-{name}-{command}", argv, 2, says))
    return out
