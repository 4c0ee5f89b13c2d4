"""Diagnostic (issue 39 note): a copy of a D4RL-layout file keeping only its best episodes by return."""
import sys
import h5py, numpy as np
src, dst, frac = sys.argv[1], sys.argv[2], float(sys.argv[3])
with h5py.File(src) as f:
    arrays = {k: f[k][()] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
ends = np.flatnonzero(arrays["terminals"] | arrays["timeouts"]) + 1
starts = np.r_[0, ends[:-1]]
rets = np.array([arrays["rewards"][s:e].sum() for s, e in zip(starts, ends)])
keep = np.argsort(-rets, kind="stable")[: max(1, int(round(frac * len(rets))))]
keep.sort()
idx = np.concatenate([np.arange(starts[i], ends[i]) for i in keep])
with h5py.File(dst, "w") as g:
    for k, v in arrays.items():
        g.create_dataset(k, data=v[idx])
print(f"{len(keep)} of {len(rets)} episodes, {len(idx)} transitions, returns {rets[keep].min():.0f}..{rets[keep].max():.0f}, mean {rets[keep].mean():.0f}")
