"""A decision-tree gate: the interpretable assignment function of a piecewise-linear policy.

    node j internal:  x[feature[j]] <= threshold[j]  ->  left[j],  else  right[j]
    node j leaf:      k = leaf[j], the sub-policy chosen   (left[j] = right[j] = -1)

Node 0 is the root. Thresholds are float32 and every comparison is a float32 comparison, so
the numpy reference, onnxruntime's TreeEnsembleClassifier and the generated C make the same
choice bit for bit: there is no arithmetic to round, only comparisons. An observation with a
NaN or +-Inf in any element is not compared at all: the choice is ERR_NONFINITE_INPUT, the
code the C header returns (NAME_ERR_NONFINITE_INPUT), and the deployed action is the safe one.

``TreeGate`` is frozen and validated on construction: one-dimensional arrays of one length,
finite float32 thresholds, every node reached exactly once from the root (no cycle, no
orphan, no shared child), depth at most MAX_DEPTH. The policy it gates checks the rest
(feature < n, leaf < d_G: ``problems``).

sklearn's DecisionTreeClassifier compares float32 inputs with float64 thresholds in exact
arithmetic (it casts X to float32 and promotes it to double for ``X[:, f] <= t``).
``float32_threshold`` gives the float32 t32 that makes the float32 comparison ``x <= t32``
decide exactly like ``x <= t`` for every float32 x: t32 is the largest float32 <= t. (If x <= t,
x is a float32 not above t, so x <= t32 by maximality; if x <= t32, then x <= t32 <= t.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hcexport.errors import BadInput

ERR_NONFINITE_INPUT = -1
"""The choice for an observation holding NaN or +-Inf: NAME_ERR_NONFINITE_INPUT of the C header."""
MAX_DEPTH = 32
"""Deepest tree accepted: the C nests one block per level (C99 guarantees 127 levels)."""
MAX_NODES = 2 * 2**16 - 1
RULE = "x[feature] <= threshold goes left (float32 comparison); NaN or Inf in any element: error -1"


def float32_threshold(t: float) -> np.float32:
    """The largest float32 <= t (t a finite double): ``x <= float32_threshold(t)`` in float32 is
    ``x <= t`` in exact arithmetic for every float32 x (module docstring)."""
    t = float(t)
    if not np.isfinite(t):
        raise BadInput(f"threshold {t!r} is not finite")
    with np.errstate(over="ignore"):
        f = np.float32(t)
    if float(f) > t:
        f = np.nextafter(f, np.float32(-np.inf))
    if not np.isfinite(f):
        raise BadInput(f"threshold {t!r} is below every finite float32")
    return np.float32(f)


def _int_array(a: Any, name: str) -> np.ndarray:
    x = np.asarray(a)
    if x.dtype.kind not in "iu" and not (x.size == 0 and x.dtype.kind == "f"):
        raise BadInput(f"tree {name} holds {x.dtype} values, expected integers")
    out = np.array(x, dtype=np.int64, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class TreeGate:
    feature: np.ndarray
    """int64 [M]: the feature an internal node compares; -1 at a leaf."""
    threshold: np.ndarray
    """float32 [M]: x[feature] <= threshold goes left; 0 at a leaf."""
    left: np.ndarray
    """int64 [M]: the node taken when the comparison holds; -1 at a leaf."""
    right: np.ndarray
    """int64 [M]: the node taken otherwise; -1 at a leaf."""
    leaf: np.ndarray
    """int64 [M]: the sub-policy a leaf chooses; -1 at an internal node."""

    def __post_init__(self) -> None:
        for name in ("feature", "left", "right", "leaf"):
            object.__setattr__(self, name, _int_array(getattr(self, name), name))
        t = np.asarray(self.threshold)
        if t.dtype != np.float32:
            raise BadInput(f"tree thresholds are {t.dtype}, expected float32 (convert with float32_threshold)")
        t = np.array(t, dtype=np.float32, copy=True)
        t.setflags(write=False)
        object.__setattr__(self, "threshold", t)
        m = self.feature.shape
        if len(m) != 1 or m[0] < 1:
            raise BadInput(f"tree feature array has shape {list(m)}, expected [nodes] with at least one node")
        if m[0] > MAX_NODES:
            raise BadInput(f"tree has {m[0]} nodes, over the limit of {MAX_NODES}")
        for name in ("threshold", "left", "right", "leaf"):
            if getattr(self, name).shape != m:
                raise BadInput(f"tree {name} has shape {list(getattr(self, name).shape)}, expected {list(m)}")
        is_leaf = self.left < 0
        n_nodes = m[0]
        for j in range(n_nodes):
            if is_leaf[j]:
                if self.left[j] != -1 or self.right[j] != -1 or self.feature[j] != -1:
                    raise BadInput(f"tree node {j} is a leaf (left -1) but has right {int(self.right[j])} and "
                                   f"feature {int(self.feature[j])}; a leaf has -1 for both")
                if self.leaf[j] < 0:
                    raise BadInput(f"tree leaf {j} chooses sub-policy {int(self.leaf[j])}, expected >= 0")
            else:
                if self.leaf[j] != -1:
                    raise BadInput(f"tree node {j} has children and chooses sub-policy {int(self.leaf[j])}; "
                                   "only a leaf chooses one")
                for side in ("left", "right"):
                    c = int(getattr(self, side)[j])
                    if not 1 <= c < n_nodes:
                        raise BadInput(f"tree node {j} has {side} child {c}, outside 1 .. {n_nodes - 1}")
                if self.feature[j] < 0:
                    raise BadInput(f"tree node {j} compares feature {int(self.feature[j])}, expected >= 0")
                if not np.isfinite(self.threshold[j]):
                    raise BadInput(f"tree node {j} has threshold {float(self.threshold[j])!r}; thresholds must be finite")
        # every node reached exactly once from the root: no cycle, no shared child, no orphan
        seen = np.zeros(n_nodes, dtype=bool)
        seen[0] = True
        depth = np.zeros(n_nodes, dtype=np.int64)
        stack = [0]
        while stack:
            j = stack.pop()
            if is_leaf[j]:
                continue
            for c in (int(self.left[j]), int(self.right[j])):
                if seen[c]:
                    raise BadInput(f"tree node {c} is reached twice (a cycle or a shared child, from node {j}); "
                                   "expected a tree")
                seen[c] = True
                depth[c] = depth[j] + 1
                if depth[c] > MAX_DEPTH:
                    raise BadInput(f"tree is deeper than {MAX_DEPTH}")
                stack.append(c)
        if not seen.all():
            raise BadInput(f"tree node {int(np.argmin(seen))} is not reached from the root")
        object.__setattr__(self, "_depth", int(depth[is_leaf].max()))

    # -- shape ---------------------------------------------------------------------------
    @property
    def nodes(self) -> int:
        return int(self.feature.shape[0])

    @property
    def is_leaf(self) -> np.ndarray:
        return self.left < 0

    @property
    def leaves(self) -> int:
        return int(self.is_leaf.sum())

    @property
    def splits(self) -> int:
        return self.nodes - self.leaves

    @property
    def depth(self) -> int:
        """Comparisons on the longest path (0 for a tree that is one leaf)."""
        return int(self._depth)  # type: ignore[attr-defined]

    def problems(self, obs_dim: int, num_subpolicies: int) -> str | None:
        """Why this tree cannot gate a policy of ``obs_dim`` features and ``num_subpolicies``
        sub-policies, or None."""
        internal = ~self.is_leaf
        bad_f = np.nonzero(internal & (self.feature >= obs_dim))[0]
        if len(bad_f):
            j = int(bad_f[0])
            return f"tree node {j} compares feature {int(self.feature[j])}; the policy has {obs_dim} features"
        bad_k = np.nonzero(self.is_leaf & (self.leaf >= num_subpolicies))[0]
        if len(bad_k):
            j = int(bad_k[0])
            return (f"tree leaf {j} chooses sub-policy {int(self.leaf[j])}; the policy has {num_subpolicies} "
                    f"(0 .. {num_subpolicies - 1})")
        return None

    # -- the choice ----------------------------------------------------------------------
    def leaf_of(self, obs: np.ndarray) -> np.ndarray:
        """int64 [N]: the leaf node each float32 observation reaches (NaN compares false, so goes
        right: only for rows ``choose`` does not refuse)."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim == 1:
            x = x[None]
        rows = np.arange(len(x))
        node = np.zeros(len(x), dtype=np.int64)
        f = np.maximum(self.feature, 0)
        with np.errstate(invalid="ignore"):
            for _ in range(self.depth):
                internal = self.left[node] >= 0
                go_left = x[rows, f[node]] <= self.threshold[node]  # float32 <= float32
                node = np.where(internal, np.where(go_left, self.left[node], self.right[node]), node)
        return node

    def choose(self, obs: np.ndarray) -> np.ndarray:
        """int64 [N]: the sub-policy of each float32 observation, or ERR_NONFINITE_INPUT for a
        row holding NaN or +-Inf."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim == 1:
            x = x[None]
        k = self.leaf[self.leaf_of(x)]
        return np.where(np.isfinite(x).all(axis=1), k, np.int64(ERR_NONFINITE_INPUT))

    def one_hot(self, obs: np.ndarray, num_subpolicies: int) -> tuple[np.ndarray, np.ndarray]:
        """(float64 [N, d_G] "logits": 1 at the chosen sub-policy, 0 elsewhere, all 0 on a
        non-finite row (as NAME_logits writes), k [N]): the tree's class scores, which the ONNX
        classifier also outputs."""
        k = self.choose(obs)
        z = np.zeros((len(k), num_subpolicies))
        ok = k >= 0
        z[np.nonzero(ok)[0], k[ok]] = 1.0
        return z, k

    # -- the regions ---------------------------------------------------------------------
    def boxes(self, obs_dim: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """[(leaf node, lo, hi)], float32 [n] each: the float32 observations reaching that leaf
        are exactly the finite ones with lo <= x <= hi elementwise. Going left at x[f] <= t sets
        hi[f] = min(hi[f], t); going right, x[f] > t, which over float32 is x[f] >= the next
        float32 above t, sets lo[f] to that. A box with lo > hi somewhere is empty."""
        big = np.float32(np.finfo(np.float32).max)
        out = []
        stack = [(0, np.full(obs_dim, -big, np.float32), np.full(obs_dim, big, np.float32))]
        while stack:
            j, lo, hi = stack.pop()
            if self.left[j] < 0:
                out.append((j, lo, hi))
                continue
            f, t = int(self.feature[j]), self.threshold[j]
            lhi, rlo = hi.copy(), lo.copy()
            lhi[f] = min(lhi[f], t)
            rlo[f] = max(rlo[f], np.nextafter(t, np.float32(np.inf)))
            stack.append((int(self.right[j]), rlo, hi))
            stack.append((int(self.left[j]), lo, lhi))
        return sorted(out, key=lambda b: b[0])

    def paths(self) -> dict[int, list[tuple[int, bool, float]]]:
        """{leaf node: [(feature, went_left, threshold), ...]} from the root down."""
        out: dict[int, list[tuple[int, bool, float]]] = {}
        stack: list[tuple[int, list]] = [(0, [])]
        while stack:
            j, path = stack.pop()
            if self.left[j] < 0:
                out[j] = path
                continue
            f, t = int(self.feature[j]), float(self.threshold[j])
            stack.append((int(self.right[j]), [*path, (f, False, t)]))
            stack.append((int(self.left[j]), [*path, (f, True, t)]))
        return out

    def simplified(self) -> TreeGate:
        """The same function with every split whose two sides choose one sub-policy folded into
        a leaf (repeated to the root), nodes renumbered in preorder."""
        def build(j: int) -> tuple[Any, ...]:
            if self.left[j] < 0:
                return ("leaf", int(self.leaf[j]))
            a, b = build(int(self.left[j])), build(int(self.right[j]))
            if a[0] == "leaf" and a == b:
                return a
            return ("split", int(self.feature[j]), self.threshold[j], a, b)
        return from_nested(build(0))

    def rules(self, feature_names: tuple[str, ...] | list[str], units: list[str] | None = None,
              leaf_note: Any = None, indent: str = "    ") -> list[str]:
        """The tree as nested if/else lines: ``if NAME <= T [UNIT]:`` ... ``-> B<k>``, thresholds
        with 6 significant digits (the exact float32 values are the node arrays); ``leaf_note(j)``
        adds text after a leaf's line (its share of steps, its fidelity)."""
        def unit(f: int) -> str:
            u = units[f] if units is not None else ""
            return f" [{u}]" if u and u not in ("unknown", "1") else ""

        out: list[str] = []

        def walk(j: int, depth: int) -> None:
            pad = indent * depth
            if self.left[j] < 0:
                note = leaf_note(j) if leaf_note is not None else ""
                out.append(f"{pad}-> B{int(self.leaf[j])}" + (f"   {note}" if note else ""))
                return
            f = int(self.feature[j])
            out.append(f"{pad}if {feature_names[f]} <= {float(self.threshold[j]):.6g}{unit(f)}:")
            walk(int(self.left[j]), depth + 1)
            out.append(f"{pad}else:  # {feature_names[f]} > {float(self.threshold[j]):.6g}")
            walk(int(self.right[j]), depth + 1)

        walk(0, 0)
        return out

    # -- plain data ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, list]:
        """Plain data: the arrays as lists, thresholds as the doubles that hold them exactly."""
        return {"feature": self.feature.tolist(), "threshold": [float(t) for t in self.threshold],
                "left": self.left.tolist(), "right": self.right.tolist(), "leaf": self.leaf.tolist()}

    @classmethod
    def read(cls, d: Any, where: str = "tree") -> TreeGate:
        """The one validating reader of ``to_dict``'s form (a checkpoint's ``tree.nodes``, an
        artifact's tree.json): every problem is one BadInput line naming ``where``."""
        keys = ("feature", "threshold", "left", "right", "leaf")
        if not isinstance(d, dict):
            raise BadInput(f"{where} is a {type(d).__name__}, expected a dict of {', '.join(keys)}")
        for key in keys:
            if key not in d:
                raise BadInput(f"missing key {where}.{key}")
        extra = sorted(str(k) for k in d if k not in keys)
        if extra:
            raise BadInput(f"unexpected key {where}.{extra[0][:40]}")
        for key in keys:
            v = d[key]
            if not isinstance(v, list) or len(v) > MAX_NODES:
                raise BadInput(f"{where}.{key} must be a list of at most {MAX_NODES} numbers")
            for x in v:
                if key == "threshold":
                    if isinstance(x, bool) or not isinstance(x, (int, float)):
                        raise BadInput(f"{where}.threshold holds {str(x)[:20]!r}, expected numbers")
                    if not np.isfinite(x):
                        raise BadInput(f"{where}.threshold holds {x!r}; thresholds must be finite")
                    with np.errstate(over="ignore"):
                        if float(np.float32(x)) != float(x):
                            raise BadInput(f"{where}.threshold holds {x!r}, which is not a float32 value")
                elif isinstance(x, bool) or not isinstance(x, int) or abs(x) > MAX_NODES:
                    raise BadInput(f"{where}.{key} holds {str(x)[:20]!r}, expected node or feature indices")
        try:
            return cls(feature=np.asarray(d["feature"], np.int64), threshold=np.asarray(d["threshold"], np.float32),
                       left=np.asarray(d["left"], np.int64), right=np.asarray(d["right"], np.int64),
                       leaf=np.asarray(d["leaf"], np.int64))
        except BadInput as e:
            raise BadInput(f"{where}: {e}") from None


def from_nested(root: tuple[Any, ...]) -> TreeGate:
    """A TreeGate from ("leaf", k) / ("split", feature, float32 threshold, left, right) tuples,
    numbered in preorder (root 0, then the left subtree, then the right)."""
    feature: list[int] = []
    threshold: list[np.float32] = []
    left: list[int] = []
    right: list[int] = []
    leaf: list[int] = []

    def add(node: tuple[Any, ...]) -> int:
        j = len(feature)
        feature.append(-1)
        threshold.append(np.float32(0.0))
        left.append(-1)
        right.append(-1)
        leaf.append(-1)
        if node[0] == "leaf":
            leaf[j] = int(node[1])
            return j
        _, f, t, a, b = node
        feature[j], threshold[j] = int(f), np.float32(t)
        left[j] = add(a)
        right[j] = add(b)
        return j

    add(root)
    return TreeGate(np.asarray(feature), np.asarray(threshold, np.float32), np.asarray(left), np.asarray(right),
                    np.asarray(leaf))


def from_sklearn_arrays(feature: np.ndarray, threshold: np.ndarray, left: np.ndarray, right: np.ndarray,
                        leaf_class: np.ndarray) -> TreeGate:
    """A TreeGate from a fitted sklearn tree's arrays (``tree_.feature``, ``tree_.threshold``
    (float64), ``children_left``, ``children_right``, and the class each leaf predicts): every
    threshold made float32 by ``float32_threshold``, so the float32 tree decides every float32
    observation exactly as sklearn does; then ``simplified``."""
    feature, left, right = np.asarray(feature), np.asarray(left), np.asarray(right)
    is_leaf = left < 0
    t32 = np.array([0.0 if is_leaf[j] else float32_threshold(threshold[j]) for j in range(len(feature))], np.float32)
    gate = TreeGate(feature=np.where(is_leaf, -1, feature), threshold=t32, left=np.where(is_leaf, -1, left),
                    right=np.where(is_leaf, -1, right), leaf=np.where(is_leaf, np.asarray(leaf_class), -1))
    return gate.simplified()
