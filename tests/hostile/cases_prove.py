"""`prove --box` files whose numbers no float32 observation can hold (issue 24, N16).

Before, a 400-digit integer crashed in float(), a 5000-digit one in json's own digit limit, and
the box [-1.7e308, 1.7e308] overflowed the bounds' matmul and then numpy's sampler: three
tracebacks. Now every bound must lie in float32's finite range, and an integer too long for it
is refused as text, before it is converted.
"""

from __future__ import annotations

from cases import Case, Env, prove_argv


def _box(data: str):
    def build(e: Env) -> list[str]:
        (e.tmp / "box.json").write_text(data)
        return [*prove_argv(e, e.ckpt()), "--box", str(e.tmp / "box.json"), "--episodes", "0"]
    return build


def _rows(last: str) -> str:
    return f"[[-1, 1], [-1, 1], [-1, 1], [-5, 5], {last}]"


def cases() -> list[Case]:
    far = r"outside float32's range \(\|bound\| <= 3\.4028235e\+38\): an observation is float32$"
    rows = [
        ("400-digit-integer", _rows(f"[-1, 1{'0' * 399}]"), r"an integer of 400 digits, " + far),
        ("5000-digit-integer", _rows(f"[-1{'0' * 4999}, 1]"), r"an integer of 5000 digits, " + far),
        ("40-digit-integer", _rows(f"[-1, 1{'0' * 39}]"), r"an integer of 40 digits, " + far),
        ("39-digit-integer-above-float32", _rows(f"[-1, 4{'0' * 38}]"),
         r"feature 4 \('pole_angular_velocity'\) holds 4e\+38, " + far),
        ("float64-max", "[[-1.7e308, 1.7e308], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]",
         r"feature 0 \('cart_position'\) holds -1\.7e\+308, " + far),
        ("just-above-float32-max", _rows("[-3.5e38, 1]"), r"holds -3\.5e\+38, " + far),
        ("named-feature-huge", '{"cart_position": [0, 1e300], "pole_angle_cos": [-1, 1], "pole_angle_sin": [-1, 1], '
         '"cart_velocity": [-1, 1], "pole_angular_velocity": [-1, 1]}', r"feature 'cart_position' holds 1e\+300, " + far),
    ]
    return [Case(f"flag-prove-box-{name}", _box(data), 2, says) for name, data, says in rows]
