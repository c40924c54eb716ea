"""
Scores over independent training runs, as the field reports them (rliable; Agarwal et al., 2021, "Deep RL at the
Edge of the Statistical Precipice"): the mean of run means with a 95% bootstrap interval over runs, the
interquartile mean over every (run, track) score with rliable's 95% stratified bootstrap interval, the tail (share
of tracks under a threshold, the worst track), the probability that one recipe beats another, and performance
profiles.

Scores are arrays of shape (runs, episodes): one row per training run, its 100 evaluation returns.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sb3_worldmodel.files import atomic_write

TAIL_THRESHOLD = 600.0
"""A track scoring under this counts in the tail (CarRacing's solved line is 900)."""
BOOTSTRAP_REPS = 2000
"""Bootstrap resamples; rliable's papers use 50,000, which changes the interval's ends by well under a point."""
BOOTSTRAP_SEED = 0
"""The bootstrap's seed: the same scores always give the same interval."""


@dataclass(frozen=True)
class Interval:
    """A point estimate with its 95% bootstrap interval."""

    value: float
    low: float
    high: float

    def text(self, digits: int = 1) -> str:
        """``value [low, high]``, each with ``digits`` decimals."""
        return f"{self.value:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"

    def __str__(self) -> str:
        return self.text()


@dataclass(frozen=True)
class ScoreSummary:
    """What a study reports about one recipe's runs."""

    runs: int
    """Independent training runs."""
    episodes: int
    """Evaluation episodes per run."""
    mean: Interval
    """Mean over runs of each run's mean return, with its interval from resampling whole runs."""
    iqm: Interval
    """Interquartile mean over every (run, episode) return, with rliable's stratified bootstrap interval (each
    track a task)."""
    run_means: list[float]
    """Each run's mean return, in run order."""
    run_stds: list[float]
    """Each run's standard deviation over its episodes."""
    tail_share: float
    """Share of all tracks (over every run) under ``tail_threshold``."""
    tail_threshold: float
    worst: float
    """The lowest return of any track of any run."""
    worst_tracks: list[dict[str, Any]]
    """The five lowest (run, seed, return), lowest first."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ScoreSummary:
        fields = dict(data)
        fields["mean"], fields["iqm"] = Interval(**fields["mean"]), Interval(**fields["iqm"])
        return cls(**fields)


@contextlib.contextmanager
def _bootstrap_random_state() -> Iterator[np.random.RandomState]:
    """
    A seeded RandomState for arch's bootstrap, with numpy's global generator seeded too (rliable draws its
    stratified resamples from it), and the global generator's state restored afterwards.
    """
    state = np.random.get_state()
    np.random.seed(BOOTSTRAP_SEED)
    try:
        with warnings.catch_warnings():  # arch's notice about its future random generator, not ours to act on
            warnings.simplefilter("ignore", FutureWarning)
            yield np.random.RandomState(BOOTSTRAP_SEED)
    finally:
        np.random.set_state(state)


def _as_scores(scores: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    array = np.asarray(scores, dtype=np.float64)
    if array.ndim != 2 or array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"scores must be (runs, episodes) with at least one of each, got shape {array.shape}")
    return array


def _interval_estimates(scores: np.ndarray) -> tuple[Interval, Interval]:
    """
    The mean of run means, its interval from resampling whole runs (a run's tracks move together: a weak run is
    weak on every track), and the IQM over every (run, track) return with rliable's stratified bootstrap, each
    track a task (runs resampled track by track, which ignores that tie and so gives a narrower interval).
    """
    from rliable import library as rly
    from rliable import metrics

    with _bootstrap_random_state() as random_state:
        point, interval = rly.get_interval_estimates(
            {"runs": scores.mean(axis=1, keepdims=True), "tracks": scores},
            lambda x: np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)]),
            reps=BOOTSTRAP_REPS,
            random_state=random_state,
        )
    mean = Interval(float(point["runs"][0]), float(interval["runs"][0][0]), float(interval["runs"][1][0]))
    iqm = Interval(float(point["tracks"][1]), float(interval["tracks"][0][1]), float(interval["tracks"][1][1]))
    return mean, iqm


def summarize(
    scores: Sequence[Sequence[float]] | np.ndarray,
    seeds: Sequence[Sequence[int]] | None = None,
    run_names: Sequence[str] | None = None,
    tail_threshold: float = TAIL_THRESHOLD,
) -> ScoreSummary:
    """
    Summarise a recipe's runs.

    :param scores: returns, shape (runs, episodes)
    :param seeds: the episode seed of each return (for the worst tracks); None: episode indices
    :param run_names: a name per run (for the worst tracks); None: run indices
    :param tail_threshold: tracks under this count in the tail
    """
    scores = _as_scores(scores)
    runs, episodes = scores.shape
    mean, iqm = _interval_estimates(scores)
    names = list(run_names) if run_names is not None else [str(i) for i in range(runs)]
    order = np.argsort(scores, axis=None, kind="stable")[:5]
    worst_tracks = []
    for flat in order:
        run, episode = divmod(int(flat), episodes)
        seed = int(seeds[run][episode]) if seeds is not None else episode
        worst_tracks.append({"run": names[run], "seed": seed, "return": float(scores[run, episode])})
    return ScoreSummary(
        runs=runs,
        episodes=episodes,
        mean=mean,
        iqm=iqm,
        run_means=[float(m) for m in scores.mean(axis=1)],
        run_stds=[float(s) for s in scores.std(axis=1)],
        tail_share=float(np.mean(scores < tail_threshold)),
        tail_threshold=float(tail_threshold),
        worst=float(scores.min()),
        worst_tracks=worst_tracks,
    )


def _probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's P(X > Y) of two (runs, tracks) score matrices: per track, the share of (run of X, run of Y) pairs
    in which X scores higher (ties count half), averaged over tracks."""
    greater = (x[:, None, :] > y[None, :, :]).mean(axis=(0, 1))
    ties = (x[:, None, :] == y[None, :, :]).mean(axis=(0, 1))
    return float(np.mean(greater + 0.5 * ties))


def probability_of_improvement(
    scores_x: Sequence[Sequence[float]] | np.ndarray, scores_y: Sequence[Sequence[float]] | np.ndarray
) -> Interval:
    """
    P(X > Y): the probability that a run of recipe X scores higher than a run of recipe Y on a track both played
    (rliable's definition: the Mann-Whitney U statistic over runs, per track, averaged over tracks), with its 95%
    stratified bootstrap interval (runs resampled per track, each recipe on its own). Both recipes must have played
    the same tracks; their numbers of runs may differ.

    Computed here with numpy, vectorised over bootstrap resamples: rliable's own loop takes minutes for 100 tracks.
    """
    x, y = _as_scores(scores_x), _as_scores(scores_y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"both recipes must play the same tracks: {x.shape[1]} episodes against {y.shape[1]}")
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    tracks = np.arange(x.shape[1])
    values = np.empty(BOOTSTRAP_REPS)
    for rep in range(BOOTSTRAP_REPS):
        xs = x[rng.integers(0, x.shape[0], size=x.shape), tracks]
        ys = y[rng.integers(0, y.shape[0], size=y.shape), tracks]
        values[rep] = _probability_of_improvement(xs, ys)
    low, high = np.percentile(values, [2.5, 97.5])
    return Interval(_probability_of_improvement(x, y), float(low), float(high))


def performance_profiles(
    scores: Mapping[str, np.ndarray | Sequence[Sequence[float]]], thresholds: np.ndarray, path: str
) -> None:
    """
    Draw the performance profile of each recipe (the share of (run, track) returns above each threshold, with its
    95% bootstrap band) into one figure at ``path`` (PNG), recipes side by side.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly

    arrays = {name: _as_scores(s) for name, s in scores.items()}
    with _bootstrap_random_state():
        profiles, bands = rly.create_performance_profile(arrays, thresholds, reps=BOOTSTRAP_REPS)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name in arrays:
        (line,) = ax.plot(thresholds, profiles[name], label=name)
        ax.fill_between(thresholds, bands[name][0], bands[name][1], color=line.get_color(), alpha=0.2)
    ax.set_xlabel("return (CarRacing: solved = 900)")
    ax.set_ylabel("share of tracks scoring above")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
