"""Risk detectors measured before any threshold: labels, rankings and their intervals (pure functions).

A detector gives every decision a score (higher = riskier). Whether it ranks risky states above
safe ones is a question of its own, separate from where a threshold is put (the trade-off
curves mix the two). Here a decision is *risky* when a collision follows within H steps:

    label_H(t) = 1  ⇔  the episode ends in a collision at state index T and T − H ≤ t ≤ T − 1

(the collision happens during the step from T − 1 to T, so the last decision before it is
positive). Over the decisions of many episodes:

* AUROC — the probability that a random positive scores above a random negative (ties count
  half), from ranks (Mann–Whitney U);
* AP — average precision: the mean of the precision at the rank of every positive;
* the fallback share a threshold needs to catch a given share (e.g. 90 %) of the positives;
* 95 % intervals by the bootstrap over *episodes* (decisions of one episode are not
  independent, so episodes, not steps, are resampled).

The non-learned baselines are geometric: the time to collision with the nearest human under
the proposed velocity (constant-velocity prediction) and the distance to the nearest human.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def collision_labels(lengths: NDArray[np.integer], collided: BoolArray, horizon: int) -> BoolArray:
    """Per decision of the concatenated episodes: does a collision follow within ``horizon`` steps?

    Args:
        lengths: (E,) decisions per episode (T: the episode ends at state index T).
        collided: (E,) the episode ended in a collision.
        horizon: H ≥ 1 steps.

    Returns:
        (Σ T,) bool, episode after episode: steps T − H … T − 1 of every collided episode.
    """
    if horizon < 1:
        raise ValueError("horizon must be at least 1")
    lengths = np.asarray(lengths, dtype=np.int64)
    steps = np.concatenate([np.arange(n) for n in lengths]) if lengths.size else np.zeros(0, np.int64)
    total = np.repeat(lengths, lengths)
    ended = np.repeat(np.asarray(collided, dtype=bool), lengths)
    return ended & (steps >= total - horizon)


@dataclass(frozen=True, slots=True)
class Ranking:
    """Decisions sorted by descending score, cut into groups of tied scores (shared by the statistics).

    Attributes:
        order: (N,) indices of the decisions, highest score first.
        group_ends: (G,) exclusive end (in ``order``) of each group of equal scores.
    """

    order: NDArray[np.int64]
    group_ends: NDArray[np.int64]

    @staticmethod
    def of(scores: FloatArray) -> Ranking:
        scores = np.asarray(scores, dtype=np.float64)
        order = np.argsort(-scores, kind="mergesort")
        s = scores[order]
        ends = np.flatnonzero(np.concatenate([s[1:] != s[:-1], [True]])) + 1 if s.size else np.zeros(0, np.int64)
        return Ranking(order=order, group_ends=ends.astype(np.int64))

    def group_sums(self, values: NDArray[np.floating]) -> NDArray[np.float64]:
        """Per tie group (G,), highest first: the sum of ``values`` (N,) or (R, N) over its decisions."""
        v = np.asarray(values, dtype=np.float64)[..., self.order]
        starts = np.concatenate([[0], self.group_ends[:-1]])
        return np.add.reduceat(v, starts, axis=-1) if v.shape[-1] else v


def _weights(labels: BoolArray, weights: NDArray[np.floating] | None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    w = np.ones(labels.shape[-1]) if weights is None else np.asarray(weights, dtype=np.float64)
    return w * labels, w * ~labels


def auroc(
    scores: FloatArray, labels: BoolArray, weights: NDArray[np.floating] | None = None, *, ranking: Ranking | None = None
) -> FloatArray | float:
    """Area under the ROC curve: P(a positive scores above a negative), ties counting half.

    Args:
        scores, labels: (N,) per decision.
        weights: (N,) or (R, N) multiplicities of the decisions (a bootstrap resample), or None.
        ranking: ``Ranking.of(scores)``, to reuse across calls.

    Returns:
        A float, or (R,) for (R, N) weights; NaN without positives or without negatives.
    """
    labels = np.asarray(labels, dtype=bool)
    rank = ranking or Ranking.of(scores)
    pos, neg = (rank.group_sums(w) for w in _weights(labels, weights))
    return _scalar(_auroc_of_groups(pos, neg))


def average_precision(
    scores: FloatArray, labels: BoolArray, weights: NDArray[np.floating] | None = None, *, ranking: Ranking | None = None
) -> FloatArray | float:
    """Average precision: the mean over positives of the precision at their threshold (NaN without positives).

    Tied scores are one threshold. Arguments as :func:`auroc`.
    """
    labels = np.asarray(labels, dtype=bool)
    rank = ranking or Ranking.of(scores)
    pos, neg = (rank.group_sums(w) for w in _weights(labels, weights))
    return _scalar(_ap_of_groups(pos, neg))


def _scalar(out: FloatArray) -> FloatArray | float:
    return float(out) if np.ndim(out) == 0 else out


def _auroc_of_groups(pos: FloatArray, neg: FloatArray) -> FloatArray:
    """AUROC from the weighted positives and negatives (…, G) of each tie group, highest score first."""
    n_pos, n_neg = pos.sum(axis=-1), neg.sum(axis=-1)
    # negatives strictly below a group = all negatives − those in this and higher groups
    below = n_neg[..., None] - np.cumsum(neg, axis=-1)
    wins = np.sum(pos * (below + 0.5 * neg), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        out: FloatArray = np.where((n_pos > 0) & (n_neg > 0), wins / (n_pos * n_neg), np.nan)
    return out


def _ap_of_groups(pos: FloatArray, neg: FloatArray) -> FloatArray:
    """Average precision from the weighted positives and negatives (…, G) of each tie group, highest first."""
    true_pos = np.cumsum(pos, axis=-1)
    seen = true_pos + np.cumsum(neg, axis=-1)
    n_pos = pos.sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        precision = np.where(seen > 0, true_pos / seen, 0.0)
        out: FloatArray = np.where(n_pos > 0, np.sum(pos * precision, axis=-1) / n_pos, np.nan)
    return out


def roc_curve(scores: FloatArray, labels: BoolArray) -> tuple[FloatArray, FloatArray]:
    """(false-positive rate, true-positive rate) at every distinct threshold, from (0, 0) to (1, 1)."""
    labels = np.asarray(labels, dtype=bool)
    rank = Ranking.of(scores)
    pos, neg = (rank.group_sums(w) for w in _weights(labels, None))
    tp, fp = np.cumsum(pos), np.cumsum(neg)
    tpr = np.concatenate([[0.0], tp / max(float(tp[-1]) if tp.size else 0.0, 1.0)])
    fpr = np.concatenate([[0.0], fp / max(float(fp[-1]) if fp.size else 0.0, 1.0)])
    return fpr, tpr


def share_to_catch(scores: FloatArray, labels: BoolArray, recall: float) -> float:
    """The share of all decisions at or above the highest threshold that catches ``recall`` of the positives.

    A detector that fires on that share of the decisions (the fallback share) flags at least
    ``recall`` of the decisions a collision follows. NaN without positives.
    """
    scores, labels = np.asarray(scores, dtype=np.float64), np.asarray(labels, dtype=bool)
    positives = np.sort(scores[labels])[::-1]
    if positives.size == 0:
        return float("nan")
    needed = int(np.ceil(recall * positives.size))
    threshold = positives[needed - 1]
    return float(np.mean(scores >= threshold))


@dataclass(frozen=True, slots=True)
class Interval:
    """A statistic and its 95 % bootstrap interval."""

    value: float
    lo: float
    hi: float


@dataclass(frozen=True, slots=True)
class EpisodeResamples:
    """R bootstrap resamples of E episodes (with replacement), for decisions stored episode after episode.

    Attributes:
        counts: (R, E) how often each episode was drawn in each resample (float64; integers).
        lengths: (E,) decisions per episode.
    """

    counts: NDArray[np.float64]
    lengths: NDArray[np.int64]

    @staticmethod
    def draw(lengths: NDArray[np.integer], resamples: int, rng: np.random.Generator) -> EpisodeResamples:
        n = np.asarray(lengths, dtype=np.int64)
        counts = np.stack([np.bincount(rng.integers(0, n.size, n.size), minlength=n.size) for _ in range(resamples)])
        return EpisodeResamples(counts=counts.astype(np.float64), lengths=n)

    @property
    def episode(self) -> NDArray[np.int64]:
        """(Σ T,) the episode of every decision."""
        return np.repeat(np.arange(self.lengths.size), self.lengths)

    def weights(self) -> NDArray[np.float64]:
        """(R, Σ T) the multiplicity of every decision in every resample."""
        return np.repeat(self.counts, self.lengths, axis=1)


BOOTSTRAP_CHUNK = 64
"""Resamples a statistic is computed over at once. Its temporaries are (chunk, N) arrays: all
1,000 resamples of a 25,000-decision benchmark at once took 1.9 GB; every row is computed
alone, so the draws are the same for any chunk size."""


@dataclass(frozen=True, slots=True)
class RankingIntervals:
    """AUROC and AP of one detector against one set of labels, with their bootstrap intervals."""

    auroc: Interval
    ap: Interval


def bootstrap_rankings(scores: FloatArray, label_sets: Sequence[BoolArray], resamples: EpisodeResamples) -> list[RankingIntervals]:
    """AUROC and AP of ``scores`` against each label set (e.g. one per horizon), with 2.5–97.5 % percentiles.

    One score's ranking and each resample's weights in rank order serve every label set and both
    statistics. The weights are integer counts, so every group sum is exact and the negatives'
    sums are the totals minus the positives': the draws are those of :func:`auroc` and
    :func:`average_precision` with ``resamples.weights()``, bit for bit.

    Args:
        scores: (N,) per decision, episode after episode.
        label_sets: (N,) bool arrays.
        resamples: the same resamples for every detector.
    """
    ranking = Ranking.of(scores)
    sorted_labels = [np.asarray(labels, dtype=bool)[ranking.order] for labels in label_sets]
    sorted_episode = resamples.episode[ranking.order]
    starts = np.concatenate([[0], ranking.group_ends[:-1]]).astype(np.int64)
    draws: list[tuple[list[FloatArray], list[FloatArray]]] = [([], []) for _ in label_sets]
    for first in range(0, resamples.counts.shape[0], BOOTSTRAP_CHUNK):
        weights = resamples.counts[first : first + BOOTSTRAP_CHUNK][:, sorted_episode]  # (chunk, N), rank order
        if not weights.shape[-1]:
            break
        total = np.add.reduceat(weights, starts, axis=-1)
        for (aurocs, aps), labels in zip(draws, sorted_labels, strict=True):
            pos = np.add.reduceat(weights * labels, starts, axis=-1)
            neg = total - pos
            aurocs.append(_auroc_of_groups(pos, neg))
            aps.append(_ap_of_groups(pos, neg))
    out = []
    for (aurocs, aps), labels in zip(draws, label_sets, strict=True):
        a = _interval(float(auroc(scores, labels, ranking=ranking)), aurocs)
        p = _interval(float(average_precision(scores, labels, ranking=ranking)), aps)
        out.append(RankingIntervals(auroc=a, ap=p))
    return out


def _interval(value: float, chunks: list[FloatArray]) -> Interval:
    draws = np.concatenate(chunks) if chunks else np.zeros(0)
    finite = draws[np.isfinite(draws)]
    if finite.size == 0:
        return Interval(value, float("nan"), float("nan"))
    lo, hi = np.percentile(finite, [2.5, 97.5])
    return Interval(value, float(lo), float(hi))
