"""verify's probe observations and reachability witnesses, where their users found them: the pure
analysis is hcexport.analysis.probes, the recipe over the task's training domain
hcexport.pipeline.reachability (compile's int8 report uses both). Kept for the files that import it
from here while they are being edited elsewhere (tests/test_quant.py, benchmarks/bench_quant.py);
new code imports the two modules."""

from __future__ import annotations

from hcexport.analysis.probes import (
    BISECTIONS,
    BOUNDARY,
    FORCED,
    RANDOM,
    REACH_TIME_LIMIT,
    SEARCH_STARTS,
    SEARCH_STEPS,
    Probes,
    Witnesses,
    bisect,
    boundary_pairs,
    check_witnesses,
    choices,
    margin_gradient,
    probes,
    search,
)
from hcexport.pipeline.reachability import reachability

__all__ = ["BISECTIONS", "BOUNDARY", "FORCED", "RANDOM", "REACH_TIME_LIMIT", "SEARCH_STARTS", "SEARCH_STEPS", "Probes",
           "Witnesses", "bisect", "boundary_pairs", "check_witnesses", "choices", "margin_gradient", "probes",
           "reachability", "search"]
