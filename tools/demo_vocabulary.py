"""The demo model's 1024-entry vocabulary: mirror pairs of official trajectories.

The official 8192-entry vocabulary is not mirror-symmetric (4317 of its entries end left of the
ego, 3875 right), and the earlier demo vocabulary, every eighth official entry, had 174 entries
whose heading at 4 s turns left by more than 5 degrees against 96 turning right: right curves had
fewer, coarser candidates. Here every entry comes with its mirror image (y and heading negated),
so a road and its mirror have the same candidates: the earlier selection and its mirror, as
pairs, keeping every pair whose entry turns by more than 5 degrees (270 each way) and an even
share of the rest (242 near-straight pairs).
"""
import numpy as np

PAIRS = 512


def mirrored(trajectories):
    """Trajectories mirrored about the ego's x axis: y and heading negated."""
    m = np.array(trajectories, np.float32, copy=True)
    m[..., 1] *= -1
    m[..., 2] *= -1
    return m


def mirror_permutation(n):
    """The index of each entry's mirror in a vocabulary laid out as [a, mirror(a), b, ...]."""
    return np.arange(n) ^ 1


def demo_vocabulary(official):
    """(1024, 40, 3) float32: PAIRS entries, each followed by its mirror."""
    official = np.asarray(official, np.float32)
    every_eighth = official[:: official.shape[0] // 1024][:1024]
    # Each pair as (the left-leaning one, its mirror): the one whose 4 s heading is >= 0 first.
    first = np.where((every_eighth[:, -1, 2] >= 0)[:, None, None], every_eighth, mirrored(every_eighth))
    turning = np.abs(np.degrees(first[:, -1, 2])) > 5.0
    keep = np.flatnonzero(turning)
    straight = np.flatnonzero(~turning)
    rest = straight[np.linspace(0, len(straight) - 1, PAIRS - len(keep)).round().astype(int)]
    pairs = first[np.sort(np.concatenate([keep, rest]))]
    return np.ascontiguousarray(np.stack([pairs, mirrored(pairs)], 1).reshape(-1, *official.shape[1:]))
