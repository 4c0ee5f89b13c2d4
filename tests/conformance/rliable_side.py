"""rliable's estimates for the score matrices in a JSON file (run in an environment with rliable
1.2.0; it needs pandas < 3 for arch 7.2). Prints JSON: point estimates and 95% intervals."""

import json
import sys

import numpy as np
from rliable import library as rly
from rliable import metrics

data = json.load(open(sys.argv[1]))
scores = {a: np.array(m) for a, m in data["matrices"].items()}  # runs x tasks
agg = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x),  # noqa: E731
                          metrics.aggregate_optimality_gap(x, 100.0)])
points, cis = rly.get_interval_estimates(scores, agg, reps=2000)
pairs = {f"{x},{y}": (scores[x], scores[y]) for x, y in data["pairs"]}
poi, poi_ci = rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=2000)
print(json.dumps({"points": {a: v.tolist() for a, v in points.items()},
                  "cis": {a: v.tolist() for a, v in cis.items()},
                  "poi": {k: float(v) for k, v in poi.items()}, "poi_ci": {k: v.tolist() for k, v in poi_ci.items()}}))
