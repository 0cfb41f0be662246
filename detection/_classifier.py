"""The false-positive classifiers: boosted trees (the default) or L2-regularised logistic regression.

Boosted trees (:func:`fit_boosted_trees`) are the detector's default: the
evidence that rejects stool is an interaction ("shaped like a polyp, and
darker than tissue beneath"), which depth-2 trees draw directly. In 4-fold
cross-validation on 14 standard phantoms both find 68 of 69 polyps of 6 mm
or more; the trees at 0.86 false positives per study, the logistic
regression at 1.0. The logistic regression stays as the simple, readable
baseline (``train_detector(..., classifier="logistic")``).

Small on purpose: a handful of training studies give a few hundred
candidates, most of them folds and plain wall, and a linear model on
standardised features is what that much data supports; its weights can be
read (which feature speaks for a polyp) and it is a few numbers in the
model file. Fitted by Newton's method (iteratively reweighted least
squares) in float64 on the exact, strictly convex objective

    sum_i w_i * log(1 + exp(-y_i f(x_i))) + l2 / 2 * |beta|^2,

with the two classes weighted to equal total weight (polyps are the rare
class). Missing features (NaN: e.g. no CT sample beneath a patch) take
the training mean, i.e. 0 after standardisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ClusterModelError

__all__ = [
    "CANDIDATE_FEATURES",
    "BoostedTrees",
    "LogisticModel",
    "candidate_feature_matrix",
    "classifier_from_dict",
    "fit_boosted_trees",
    "fit_logistic",
]

SOFT_TISSUE_HU = 20.0

# What the classifier reads of a candidate, in this order (transforms in candidate_feature_matrix).
CANDIDATE_FEATURES = (
    "log_diameter_mm",
    "log_cap_area_mm2",
    "cap_fraction",
    "ridge_fraction",
    "mean_shape_index",
    "mean_curvedness_per_mm",
    "ct_median_hu",
    "ct_excess_std_hu",
    "ct_gas_fraction",
    "log_area_scale",
    "closeness",
    "from_image",
    "ct_peak_hu",
    "raised_x_ct_darkness",
    "raised_x_ct_gas",
    "ct_shallow_median_hu",
    "ct_shallow_darkness",
    "raised_x_ct_shallow_darkness",
)


def candidate_feature_matrix(candidates) -> np.ndarray:
    """(n, len(CANDIDATE_FEATURES)) float64 from candidates' :class:`CandidateFeatures` (NaN where not measured)."""
    rows = []
    for c in candidates:
        f = c.features
        cap = np.log1p(f.cap_area_mm2)
        # How much the candidate stands out of the wall, by shape or by the flattening's shrinking.
        raised = cap + max(0.0, f.log_area_scale) if np.isfinite(f.log_area_scale) else cap
        # How far the tissue beneath falls short of soft tissue (polyps are 20-60 HU; stool is darker).
        peak = f.ct_peak_hu if np.isfinite(f.ct_peak_hu) else SOFT_TISSUE_HU
        darkness = max(0.0, SOFT_TISSUE_HU - peak) / 100.0
        shallow = f.ct_median_by_depth_hu[0] if f.ct_median_by_depth_hu else np.nan
        shallow_dark = max(0.0, SOFT_TISSUE_HU - shallow) / 100.0 if np.isfinite(shallow) else 0.0
        # The spread beneath that the study's noise does not explain (variances add): stool's texture,
        # not the scanner's dose. Without a noise figure, the spread as measured.
        noise = f.ct_noise_sd_hu
        excess = np.sqrt(max(f.ct_std_hu**2 - noise**2, 0.0)) if np.isfinite(noise) else f.ct_std_hu
        rows.append(
            [
                np.log(max(c.diameter_mm, 1e-3)),
                cap,
                f.cap_fraction,
                f.ridge_fraction,
                f.mean_shape_index,
                f.mean_curvedness_per_mm,
                f.ct_median_hu / 100.0,
                excess / 100.0,
                f.ct_gas_fraction,
                f.log_area_scale,
                f.closeness,
                1.0 if f.source == "biopsy image" else 0.0,
                f.ct_peak_hu / 100.0,
                # Texture matters where the shape says polyp: a ball of stool is dark and has gas in it.
                raised * darkness,
                raised * f.ct_gas_fraction,
                # The same at the shallowest depth (1.5 mm), where most of a small ball's interior is.
                shallow / 100.0,
                shallow_dark,
                raised * shallow_dark,
            ]
        )
    return np.asarray(rows, dtype=np.float64).reshape(-1, len(CANDIDATE_FEATURES))


def _sigmoid(f: np.ndarray) -> np.ndarray:
    """1 / (1 + exp(-f)) without overflow or underflow for any f."""
    e = np.exp(-np.minimum(np.abs(f), 700.0))  # exp(-700) is still a normal float64
    return np.where(f >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def _check_features(names: tuple[str, ...], source: str) -> None:
    if names != CANDIDATE_FEATURES:
        raise ClusterModelError(f"{source}: classifier reads features {list(names)}, this latticecad makes "
                                f"{list(CANDIDATE_FEATURES)}")  # fmt: skip


class _Classifier:
    """What the detector asks of a false-positive classifier: log-odds, and the probability from them."""

    def decision(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - every classifier defines it
        raise NotImplementedError

    def probability(self, x: np.ndarray) -> np.ndarray:
        """``P(polyp)`` of each row, computed without overflow for any log-odds."""
        return _sigmoid(self.decision(x))


@dataclass(frozen=True, eq=False)
class LogisticModel(_Classifier):
    """``P(polyp | x) = 1 / (1 + exp(-(bias + weights . (x - mean) / scale)))``.

    Attributes
    ----------
    feature_names : tuple of str
    mean, scale : (d,) float64
        Standardisation from the training candidates.
    weights : (d,) float64
    bias : float
    l2 : float
        The regularisation it was fitted with.
    """

    feature_names: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: float
    l2: float

    def decision(self, x: np.ndarray) -> np.ndarray:
        """The linear score ``f(x)`` (log-odds) of each row of ``x``."""
        z = (np.asarray(x, dtype=np.float64) - self.mean) / self.scale
        z = np.where(np.isfinite(z), z, 0.0)
        return self.bias + z @ self.weights

    def to_dict(self) -> dict:
        return {
            "kind": "logistic regression",
            "features": list(self.feature_names),
            "mean": self.mean.tolist(),
            "scale": self.scale.tolist(),
            "weights": self.weights.tolist(),
            "bias": self.bias,
            "l2": self.l2,
        }

    @classmethod
    def from_dict(cls, doc, source: str) -> LogisticModel:
        try:
            names = tuple(str(n) for n in doc["features"])
            model = cls(
                names,
                np.asarray(doc["mean"], dtype=np.float64),
                np.asarray(doc["scale"], dtype=np.float64),
                np.asarray(doc["weights"], dtype=np.float64),
                float(doc["bias"]),
                float(doc["l2"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ClusterModelError(f"{source}: missing or malformed classifier field ({exc})") from exc
        d = len(names)
        _check_features(names, source)
        if not (model.mean.shape == model.scale.shape == model.weights.shape == (d,)) or not np.all(model.scale > 0):
            raise ClusterModelError(f"{source}: classifier arrays do not match its {d} features")
        return model


def _training_data(x, y) -> tuple[np.ndarray, np.ndarray]:
    """Features as float64 and labels as bool, checked: one label per row, both classes present."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=bool)
    if x.ndim != 2 or len(x) != len(y):
        raise ClusterModelError(f"classifier training: features {x.shape} and labels {y.shape} do not match")
    if y.all() or not y.any():
        raise ClusterModelError(f"classifier training needs both polyp and other candidates; got {int(y.sum())} "
                                f"polyp of {len(y)}")  # fmt: skip
    return x, y


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1.0, max_iter: int = 100, tol: float = 1e-10) -> LogisticModel:
    """Fit :class:`LogisticModel` on rows ``x`` with labels ``y`` (True: polyp).

    Parameters
    ----------
    x : (n, d) float
        NaN entries are treated as missing (the training mean).
    y : (n,) bool
        Needs both classes.
    l2 : float
        Ridge penalty on the weights (not the bias), > 0: keeps the fit finite on separable data.
    """
    x, y = _training_data(x, y)
    if not (np.isfinite(l2) and l2 > 0):
        raise ClusterModelError(f"l2 must be positive, got {l2!r}")
    mean = np.array([np.nanmean(c) if np.isfinite(c).any() else 0.0 for c in x.T])
    std = np.array([np.nanstd(c) if np.isfinite(c).any() else 0.0 for c in x.T])
    scale = np.where(std > 1e-12, std, 1.0)  # a constant feature stays 0 after standardisation
    z = (x - mean) / scale
    z = np.where(np.isfinite(z), z, 0.0)
    a = np.column_stack([np.ones(len(z)), z])
    # Equal total weight per class, summing to n.
    w = np.where(y, len(y) / (2.0 * y.sum()), len(y) / (2.0 * (~y).sum()))
    t = np.where(y, 1.0, -1.0)
    penalty = np.full(a.shape[1], l2)
    penalty[0] = 0.0
    beta = np.zeros(a.shape[1])
    for _ in range(max_iter):
        f = a @ beta
        p = 0.5 * (1.0 + np.tanh(0.5 * t * f))  # sigma(t f), stable
        grad = -(a.T @ (w * t * (1.0 - p))) + penalty * beta
        hess = (a.T * (w * p * (1.0 - p))) @ a + np.diag(penalty)
        step = np.linalg.solve(hess + 1e-12 * np.eye(len(beta)), grad)
        beta -= step
        if np.max(np.abs(step)) < tol:
            break
    else:
        raise ClusterModelError(f"classifier training did not converge in {max_iter} Newton steps")
    return LogisticModel(CANDIDATE_FEATURES if x.shape[1] == len(CANDIDATE_FEATURES) else tuple(
        f"x{i}" for i in range(x.shape[1])), mean, scale, beta[1:].copy(), float(beta[0]), float(l2))  # fmt: skip


# --------------------------------------------------------------------------
# Boosted trees: when the evidence is "a cap, and dark beneath": an interaction a line cannot draw
# --------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class BoostedTrees(_Classifier):
    """Gradient-boosted regression trees on the log-odds: ``P(polyp | x) = sigma(prior + lr * sum_t tree_t(x))``.

    Trees are stored flat: node ``k`` of a tree sends ``x`` to ``left[k]`` when
    ``x[feature[k]] <= threshold[k]``, else to ``right[k]``; a leaf has
    ``feature[k] == -1`` and its log-odds step in ``value[k]``. Missing values
    (NaN) take the training median.

    Attributes
    ----------
    feature_names : tuple of str
    median : (d,) float64
    trees : tuple of dict
        Each ``{"feature", "threshold", "left", "right", "value"}`` arrays of one tree.
    learning_rate, prior : float
    """

    feature_names: tuple[str, ...]
    median: np.ndarray
    trees: tuple
    learning_rate: float
    prior: float

    def decision(self, x: np.ndarray) -> np.ndarray:
        """The log-odds of each row of ``x``."""
        x = np.asarray(x, dtype=np.float64)
        x = np.where(np.isfinite(x), x, self.median)
        f = np.full(len(x), self.prior)
        rows = np.arange(len(x))
        for t in self.trees:
            node = np.zeros(len(x), dtype=np.int64)
            while True:
                inner = t["feature"][node] >= 0
                if not inner.any():
                    break
                k = node[inner]
                go_left = x[rows[inner], t["feature"][k]] <= t["threshold"][k]
                node[inner] = np.where(go_left, t["left"][k], t["right"][k])
            f += self.learning_rate * t["value"][node]
        return f

    def to_dict(self) -> dict:
        return {
            "kind": "boosted trees",
            "features": list(self.feature_names),
            "median": self.median.tolist(),
            "learning_rate": self.learning_rate,
            "prior": self.prior,
            "trees": [{k: v.tolist() for k, v in t.items()} for t in self.trees],
        }

    @classmethod
    def from_dict(cls, doc, source: str) -> BoostedTrees:
        try:
            names = tuple(str(n) for n in doc["features"])
            trees = tuple(
                {"feature": np.asarray(t["feature"], dtype=np.int64), "threshold": np.asarray(t["threshold"], float),
                 "left": np.asarray(t["left"], dtype=np.int64), "right": np.asarray(t["right"], dtype=np.int64),
                 "value": np.asarray(t["value"], float)}
                for t in doc["trees"])  # fmt: skip
            model = cls(names, np.asarray(doc["median"], float), trees, float(doc["learning_rate"]), float(doc["prior"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ClusterModelError(f"{source}: missing or malformed classifier field ({exc})") from exc
        _check_features(names, source)
        for t in trees:
            n = len(t["value"])
            inner = t["feature"] >= 0
            if not all(len(a) == n for a in t.values()) or (t["feature"] >= len(names)).any() or (
                    inner & ((t["left"] <= 0) | (t["left"] >= n) | (t["right"] <= 0) | (t["right"] >= n))).any():  # fmt: skip
                raise ClusterModelError(f"{source}: a malformed tree")
        return model


def classifier_from_dict(doc, source: str):
    """A :class:`LogisticModel` or :class:`BoostedTrees` from its ``to_dict`` form."""
    kind = doc.get("kind", "logistic regression") if isinstance(doc, dict) else None
    if kind == "logistic regression":
        return LogisticModel.from_dict(doc, source)
    if kind == "boosted trees":
        return BoostedTrees.from_dict(doc, source)
    raise ClusterModelError(f"{source}: unknown classifier kind {kind!r}")


def _split_candidates(x: np.ndarray, n_bins: int) -> list[np.ndarray]:
    """Per feature, the thresholds tried: inner quantiles of the training values (distinct)."""
    qs = np.linspace(0.0, 1.0, n_bins + 1)[1:-1]
    return [np.unique(np.quantile(c, qs)) for c in x.T]


def _grow_tree(x, g, h, depth: int, l2: float, min_leaf: int, edges) -> dict:
    """One regression tree on gradients ``g`` and Hessians ``h`` (Newton leaves, exact best split per node)."""
    feature, threshold, left, right, value = [], [], [], [], []

    def add(idx: np.ndarray, level: int) -> int:
        k = len(value)
        gs, hs = g[idx].sum(), h[idx].sum()
        feature.append(-1), threshold.append(0.0), left.append(0), right.append(0), value.append(-gs / (hs + l2))
        if level == depth or len(idx) < 2 * min_leaf:
            return k
        base = gs * gs / (hs + l2)
        best = (1e-12, -1, 0.0)
        for j, e in enumerate(edges):
            if e.size == 0:
                continue
            bins = np.searchsorted(e, x[idx, j], side="left")  # x <= e[b] for b >= bins
            gl = np.cumsum(np.bincount(bins, weights=g[idx], minlength=e.size + 1))[:-1]
            hl = np.cumsum(np.bincount(bins, weights=h[idx], minlength=e.size + 1))[:-1]
            nl = np.cumsum(np.bincount(bins, minlength=e.size + 1))[:-1]
            ok = (nl >= min_leaf) & (len(idx) - nl >= min_leaf)
            gain = np.where(ok, gl**2 / (hl + l2) + (gs - gl) ** 2 / (hs - hl + l2) - base, -np.inf)
            b = int(np.argmax(gain))
            if gain[b] > best[0]:
                best = (float(gain[b]), j, float(e[b]))
        if best[1] < 0:
            return k
        _, j, thr = best
        go = x[idx, j] <= thr
        feature[k], threshold[k] = j, thr
        left[k] = add(idx[go], level + 1)
        right[k] = add(idx[~go], level + 1)
        return k

    add(np.arange(len(g)), 0)
    return {"feature": np.array(feature, dtype=np.int64), "threshold": np.array(threshold),
            "left": np.array(left, dtype=np.int64), "right": np.array(right, dtype=np.int64), "value": np.array(value)}  # fmt: skip


def fit_boosted_trees(
    x: np.ndarray,
    y: np.ndarray,
    n_trees: int = 100,
    depth: int = 2,
    learning_rate: float = 0.1,
    l2: float = 1.0,
    min_leaf: int = 5,
    n_bins: int = 32,
) -> BoostedTrees:
    """Fit :class:`BoostedTrees` (logistic loss, classes weighted equally, deterministic).

    Each round fits a depth-``depth`` tree to the loss's gradient and Hessian
    (Newton steps in the leaves, ridge ``l2``), trying at most ``n_bins - 1``
    quantile thresholds per feature and keeping leaves of at least
    ``min_leaf`` candidates, and adds ``learning_rate`` times it.
    """
    x, y = _training_data(x, y)
    if not (n_trees >= 1 and depth >= 1 and 0 < learning_rate <= 1 and l2 >= 0 and min_leaf >= 1):
        raise ClusterModelError(f"bad boosting parameters: {n_trees} trees, depth {depth}, rate {learning_rate}, "
                                f"l2 {l2}, min_leaf {min_leaf}")  # fmt: skip
    median = np.array([np.nanmedian(c) if np.isfinite(c).any() else 0.0 for c in x.T])
    x = np.where(np.isfinite(x), x, median)
    w = np.where(y, len(y) / (2.0 * y.sum()), len(y) / (2.0 * (~y).sum()))
    target = y.astype(np.float64)
    edges = _split_candidates(x, n_bins)
    model = BoostedTrees(
        CANDIDATE_FEATURES if x.shape[1] == len(CANDIDATE_FEATURES) else tuple(f"x{i}" for i in range(x.shape[1])),
        median, (), float(learning_rate), 0.0,
    )  # fmt: skip
    f = np.zeros(len(y))
    trees = []
    for _ in range(int(n_trees)):
        p = 0.5 * (1.0 + np.tanh(0.5 * f))
        tree = _grow_tree(x, w * (p - target), w * p * (1.0 - p), int(depth), float(l2), int(min_leaf), edges)
        trees.append(tree)
        f += learning_rate * BoostedTrees(model.feature_names, median, (tree,), 1.0, 0.0).decision(x)
    return BoostedTrees(model.feature_names, median, tuple(trees), float(learning_rate), 0.0)
