"""`sweep`'s address and its folder (issue 24, N14, N7).

A 300-character --address host gave an idna UnicodeError traceback (N14); other hosts and ports
that cannot be an address are one line too, before anything starts. A sweep folder whose cells
would be written through a symbolic link, or over a file, is refused before Ray starts. (What a
rerun does with a stale, forged or malformed result.json is not an error but "running it again":
tests/test_sweep.py, test_a_stale_forged_or_malformed_cell_is_not_reused, tests it without Ray,
and test_a_killed_worker_is_retried_and_the_cell_resumes with a forged record on a real cluster.)
"""

from __future__ import annotations

from collections.abc import Callable

from cases import ENV, Case, Env

CELL = f"{ENV}-seed0-hc2"


def sw(*extra: str, before: Callable[[Env], None] | None = None) -> Callable[[Env], list[str]]:
    """A one-cell sweep into e.out (``extra`` flags added), after ``before(e)`` planted its folder."""
    def build(e: Env) -> list[str]:
        if before is not None:
            before(e)
        return ["sweep", "--envs", ENV, "--seeds", "0", "--subpolicies", "2", "--steps", "100", "-o", str(e.out),
                "--quiet", *extra]
    return build


def address(value: str) -> Callable[[Env], list[str]]:
    return sw(f"--address={value}")  # attached: a value may begin with '-'



def _cell_links_elsewhere(e: Env) -> None:
    (e.out / "cells").mkdir(parents=True)
    (e.tmp / "elsewhere").mkdir()
    (e.out / "cells" / CELL).symlink_to(e.tmp / "elsewhere")
    (e.out / "keep.txt").write_text("mine")


def _cells_link_elsewhere(e: Env) -> None:
    e.out.mkdir()
    (e.tmp / "elsewhere").mkdir()
    (e.out / "cells").symlink_to(e.tmp / "elsewhere")
    (e.out / "keep.txt").write_text("mine")


def _cell_is_a_file(e: Env) -> None:
    (e.out / "cells").mkdir(parents=True)
    (e.out / "cells" / CELL).write_text("not a folder")
    (e.out / "keep.txt").write_text("mine")


def _result_is_a_folder(e: Env) -> None:
    (e.out / "cells" / CELL / "result.json").mkdir(parents=True)
    (e.out / "keep.txt").write_text("mine")


def cases() -> list[Case]:
    long_host = "a" * 300
    rows = [
        ("host-300-characters", address(f"{long_host}:6379"),
         r"--address 'a{20,}\.\.\.: the host is 300 characters long; a host name has at most 253$"),
        ("label-64-characters", address(f"{'b' * 64}.example:6379"), r"is not a host name \(letters, digits"),
        ("ray-url-300-characters", address(f"ray://{long_host}:10001"), "the host is 300 characters long"),
        ("port-70000", address("127.0.0.1:70000"), r"port '70000' is not a number from 1 to 65535$"),
        ("port-0", address("127.0.0.1:0"), r"port '0' is not a number from 1 to 65535$"),
        ("port-huge", address("127.0.0.1:" + "9" * 400), r"port '9{5,}\.\.\. is not a number from 1 to 65535$"),
        ("port-arabic-digits", address("127.0.0.1:\u0661\u0662"), r"is not a number from 1 to 65535"),
        ("port-empty", address("localhost:"), r"expected HOST:PORT"),
        ("host-empty", address(":6379"), r"--address ':6379': expected HOST:PORT"),
        ("ray-url-empty", address("ray://"), r"expected HOST:PORT"),
        ("host-space", address("local host:6379"), r"'local host' is not a host name"),
        ("host-nul", address("local\0host:6379"), r"is not a host name"),
        ("host-newline", address("evil\nhost:6379"), r"is not a host name"),
        ("host-bidi", address("\u202egoogle.com:6379"), r"is not a host name"),
        ("host-non-ascii", address("b\u00fccher.example:6379"), r"is not a host name"),
        ("host-url", address("http://example.com:6379"), r"'http://example\.com' is not a host name"),
        ("host-leading-hyphen", address("-x.example:6379"), r"is not a host name"),
        ("host-empty-label", address("a..b:6379"), r"'a\.\.b' is not a host name"),
        ("ipv6-unbracketed", address("::1:6379"), r"'::1' is not a host name .* an \[IPv6\] address"),
        ("ipv6-bad", address("[::zz]:6379"), r"'\[::zz\]' is not an IPv6 address"),
    ]
    out = [Case(f"flag-sweep-address-{name}", build, 2, says) for name, build, says in rows]
    keep = ("out/keep.txt",)
    out += [
        Case("op-sweep-cell-is-a-symlink", sw(before=_cell_links_elsewhere), 2,
             rf"cells/{CELL} is a symlink; a sweep writes its cells into plain folders", keep),
        Case("op-sweep-cells-is-a-symlink", sw(before=_cells_link_elsewhere), 2,
             r"cells is a symlink; a sweep writes its cells into plain folders", keep),
        Case("op-sweep-cell-is-a-file", sw(before=_cell_is_a_file), 2, rf"cells/{CELL} is not a folder", keep),
        Case("op-sweep-result-is-a-folder", sw(before=_result_is_a_folder), 2,
             rf"cells/{CELL}/result\.json is a folder; remove it", keep),
    ]
    return out + ray_cases()


def _garbage_snapshot(e: Env) -> None:
    d = e.out / "cells" / CELL
    d.mkdir(parents=True)
    (d / "model.snapshot.pt").write_bytes(b"not a snapshot")


def ray_cases() -> list[Case]:
    """A sweep whose cell fails on a real local cluster (the one case here that starts Ray): the
    error is one line, with nothing of Ray's own on stderr (N15)."""
    return [Case("op-sweep-a-cell-fails-on-ray", sw(before=_garbage_snapshot), 1,
                 rf"1 of 1 cells failed; {CELL}: .*model\.snapshot\.pt", ("out/cells",))]
