"""How `fasa tune` splits its error budget alpha over the candidates, fixed before any episode (pure Python).

The search bisects over the static N in 1..K-1 (:mod:`fasa.tuning.sequential`): kept means go left (fewer
steps), any other exit go right. The first candidate it wrongly keeps lies in a *left-antichain* (a set of nodes
none of which lies in another's left subtree), so the statics' shares need only sum to alpha over every
left-antichain, not over every node: :func:`antichain_weights` builds such weights, :func:`alpha_split` adds the
adaptive candidates and scales. Why the union bound holds is in :mod:`fasa.tuning.sequential`'s docstring.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from fasa.tuning.betting import ALPHA


def bisection_depths(steps: Sequence[int], base_steps: int) -> dict[int, int]:
    """Each static N's depth in the bisection tree over (0, K): the midpoint of an interval is tested
    before the midpoints of its halves. Steps the tree never reaches (not in ``steps``) take the next depth."""
    wanted = set(steps)
    depths: dict[int, int] = {}
    level = [(0, base_steps)]
    depth = 0
    while level and len(depths) < len(wanted):
        following = []
        for lo, hi in level:
            if hi - lo < 2:
                continue
            options = [n for n in sorted(wanted) if lo < n < hi and n not in depths]
            if not options:
                continue
            mid = min(options, key=lambda n: (abs(n - (lo + hi) / 2), n))
            depths[mid] = depth
            following += [(lo, mid), (mid, hi)]
        level, depth = following, depth + 1
    return depths


def bisection_tree(steps: Sequence[int], base_steps: int) -> dict[int, tuple[int | None, int | None]]:
    """Each static N's (left child, right child) in the bisection tree over (0, K), built by the rule the search
    follows: in an interval, the N nearest its midpoint (the smaller on a tie), then the two halves."""
    wanted = sorted(set(steps))
    tree: dict[int, tuple[int | None, int | None]] = {}

    def build(lo: int, hi: int) -> int | None:
        options = [n for n in wanted if lo < n < hi]
        if not options:
            return None
        mid = min(options, key=lambda n: (abs(n - (lo + hi) / 2), n))
        tree[mid] = (build(lo, mid), build(mid, hi))
        return mid

    build(0, base_steps)
    return tree


def tree_root(tree: Mapping[int, tuple[int | None, int | None]]) -> int | None:
    children = {c for pair in tree.values() for c in pair if c is not None}
    return next((n for n in tree if n not in children), None)


def heaviest_left_antichain(tree: Mapping[int, tuple[int | None, int | None]], weights: Mapping[int, float]) -> float:
    """The largest total weight of a left-antichain (nodes none of which lies in another's left subtree): a node
    and the best of its right subtree, or the best of its left subtree and of its right one."""

    def best(node: int | None) -> float:
        if node is None:
            return 0.0
        left, right = tree[node]
        return best(right) + max(weights[node], best(left))

    return best(tree_root(tree))


def antichain_weights(steps: Sequence[int], base_steps: int) -> dict[int, float]:
    """Weights for the static candidates with which every left-antichain of the bisection tree sums to at most 1
    (exactly 1 at the heaviest): a node weighs as much as the heaviest left-antichain of its left subtree (1 where
    it has none), so that keeping it or any set below its left costs the same share; then all are scaled."""
    tree = bisection_tree(steps, base_steps)
    raw: dict[int, float] = {}

    def best(node: int | None) -> float:
        if node is None:
            return 0.0
        left, right = tree[node]
        below = best(left)
        raw[node] = below if left is not None else 1.0
        return best(right) + max(raw[node], below)

    total = best(tree_root(tree))
    return {n: w / total for n, w in raw.items()}


def alpha_split(statics: Sequence[int], adaptive: Sequence[str], base_steps: int, alpha: float = ALPHA) -> dict:
    """Each candidate's share of ``alpha``, fixed before any episode: static N by :func:`antichain_weights`, each
    adaptive one as much as the root; normalized so that the statics' heaviest left-antichain and the adaptive
    candidates together sum to ``alpha`` (the union bound of the module's docstring)."""
    weights = {f"static-{n}": w for n, w in antichain_weights(statics, base_steps).items()}
    tree = bisection_tree(statics, base_steps)
    root = tree_root(tree)
    adaptive_weight = weights[f"static-{root}"] if root is not None else 1.0
    weights.update({name: adaptive_weight for name in adaptive})
    total = (1.0 if statics else 0.0) + adaptive_weight * len(adaptive)
    return {name: alpha * w / total for name, w in weights.items()}


__all__ = [
    "alpha_split",
    "antichain_weights",
    "bisection_depths",
    "bisection_tree",
    "heaviest_left_antichain",
    "tree_root",
]
