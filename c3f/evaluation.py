"""Env-agnostic evaluation statistics: normalised scores, bootstrap confidence intervals, the IQM.

* :func:`normalised_score` puts returns on a task-free scale: 0 at a floor policy (e.g. the
  navigation :class:`~c3f.envs.navigation.policies.StopPolicy`), 1 at a reference policy (e.g. the
  scripted :class:`~c3f.envs.navigation.policies.GreedyAssignmentPolicy`), so that tasks with
  different reward scales can be averaged.
* :func:`bootstrap_ci` is the percentile-bootstrap interval of a mean over runs (seeds).
* :func:`iqm` is the interquartile mean (Agarwal et al., 2021), robust to outlier runs.

Examples:
    >>> normalised_score(4000.0, stop_return=3000.0, reference_return=5000.0)
    0.5
    >>> mean, low, high = bootstrap_ci([1.0, 2.0, 3.0, 4.0], n_resamples=1000, seed=0)
    >>> low <= mean <= high
    True
    >>> iqm([1.0, 2.0, 3.0, 100.0])
    2.5
"""

from __future__ import annotations

from numbers import Integral
from typing import Any

import numpy as np
import torch

__all__ = ["bootstrap_ci", "interval_text", "iqm", "normalised_score"]


def _finite_array(value: Any, name: str) -> np.ndarray:
    """``value`` (float, array-like or tensor) as a float64 array; ValueError naming it otherwise."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        if value.is_complex():
            raise ValueError(f"{name} has dtype {value.dtype}; expected real numbers")
        value = value.double().numpy()
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} is not numeric; expected a number, array or tensor") from None
    if not np.isfinite(array).all():
        raise ValueError(f"{name}={value!r} has non-finite entries; expected finite numbers")
    return array


def normalised_score(returns: Any, stop_return: Any, reference_return: Any) -> Any:
    """``(returns - stop_return) / (reference_return - stop_return)``: 0 at the stop (floor)
    policy's return, 1 at the reference policy's.

    Broadcasts like numpy (e.g. ``returns [S, K]`` against per-task ``[K]`` references). The
    result takes the type of the inputs: a torch tensor if any input is one (dtype of
    ``returns`` if it is floating, else float32, on its device), a numpy array if any input is an
    array, else a float.

    Args:
        returns: the returns to normalise.
        stop_return: return of the floor policy (score 0).
        reference_return: return of the reference policy (score 1).

    Raises:
        ValueError: naming the argument, if an input is not numeric or not finite, or if
            ``reference_return`` equals ``stop_return`` (anywhere, after broadcasting).

    Examples:
        >>> normalised_score(3000.0, 3000.0, 5000.0), normalised_score(5000.0, 3000.0, 5000.0)
        (0.0, 1.0)
        >>> import numpy as np, torch
        >>> normalised_score(np.array([2000.0, 6000.0]), 3000.0, 5000.0)
        array([-0.5,  1.5])
        >>> normalised_score(torch.tensor([4000.0]), 3000.0, 5000.0)
        tensor([0.5000])
        >>> normalised_score(1.0, 2.0, 2.0)
        Traceback (most recent call last):
        ...
        ValueError: reference_return=2.0 equals stop_return=2.0; expected a reference return different from the stop return (the score would divide by zero)
    """
    inputs = {"returns": returns, "stop_return": stop_return, "reference_return": reference_return}
    arrays = {name: _finite_array(value, name) for name, value in inputs.items()}
    span = arrays["reference_return"] - arrays["stop_return"]
    if (span == 0).any():
        raise ValueError(
            f"reference_return={reference_return!r} equals stop_return={stop_return!r}; expected a reference "
            "return different from the stop return (the score would divide by zero)"
        )
    score = (arrays["returns"] - arrays["stop_return"]) / span
    tensors = [value for value in inputs.values() if isinstance(value, torch.Tensor)]
    if tensors:
        like = returns if isinstance(returns, torch.Tensor) else tensors[0]
        dtype = like.dtype if like.dtype.is_floating_point else torch.float32
        return torch.as_tensor(score, dtype=dtype, device=like.device)
    if any(isinstance(value, np.ndarray) for value in inputs.values()):
        return score
    return float(score)


def bootstrap_ci(
    values: Any, *, confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0
) -> tuple[Any, Any, Any]:
    """The mean over axis 0 (runs, e.g. seeds) and its percentile-bootstrap confidence interval.

    Draws ``n_resamples`` resamples of the ``S`` runs with replacement (``numpy`` generator
    ``default_rng(seed)``, one ``[n_resamples, S]`` index draw), takes each resample's mean and
    returns the ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` percentiles of those means
    (linear interpolation). Same inputs, same interval. With one run the interval collapses to it.

    Args:
        values: ``[S]`` or ``[S, ...]`` (trailing dims are independent statistics, e.g. episodes
            of a learning curve); floats, arrays or tensors.

    Keyword Args:
        confidence: level of the interval, in ``(0, 1)``.
        n_resamples: bootstrap resamples, >= 1.
        seed: seed of the resampling generator.

    Returns:
        ``(mean, low, high)``: floats for ``[S]`` values, float64 arrays of shape ``values.shape[1:]``
        otherwise.

    Raises:
        ValueError: naming the argument, for empty or non-finite values or a bad setting.

    Examples:
        >>> mean, low, high = bootstrap_ci([0.0, 1.0], n_resamples=2000, seed=0)
        >>> mean, low, high  # resample means are 0, 0.5 or 1
        (0.5, 0.0, 1.0)
        >>> bootstrap_ci([[1.0, 10.0]], n_resamples=10)  # one run: the point
        (array([ 1., 10.]), array([ 1., 10.]), array([ 1., 10.]))
    """
    array = _finite_array(values, "values")
    if array.ndim == 0 or array.shape[0] == 0:
        raise ValueError(f"values has shape {array.shape}; expected [S, ...] with S >= 1 runs")
    if not (isinstance(confidence, int | float) and not isinstance(confidence, bool) and 0 < confidence < 1):
        raise ValueError(f"confidence={confidence!r} is invalid; expected a number in (0, 1)")
    if not isinstance(n_resamples, Integral) or isinstance(n_resamples, bool) or n_resamples < 1:
        raise ValueError(f"n_resamples={n_resamples!r} is invalid; expected an int >= 1")
    if not isinstance(seed, Integral) or isinstance(seed, bool):
        raise ValueError(f"seed={seed!r} is not an int; expected an int")
    rng = np.random.default_rng(seed)
    runs = array.shape[0]
    index = rng.integers(0, runs, size=(n_resamples, runs))
    resample_means = array[index].mean(axis=1)  # [n_resamples, ...]
    tail = 100 * (1 - confidence) / 2
    mean = array.mean(axis=0)
    low = np.percentile(resample_means, tail, axis=0)
    high = np.percentile(resample_means, 100 - tail, axis=0)
    if array.ndim == 1:
        return float(mean), float(low), float(high)
    return mean, low, high


def interval_text(mean: float, low: float, high: float) -> str:
    """``"mean [low, high]"`` with two decimals, as the recipes' tables print a :func:`bootstrap_ci`.

    Examples:
        >>> interval_text(*bootstrap_ci([0.0, 1.0], n_resamples=2000))
        '0.50 [0.00, 1.00]'
    """
    return f"{mean:.2f} [{low:.2f}, {high:.2f}]"


def iqm(values: Any) -> float:
    """The interquartile mean: the mean of the values left after cutting ``floor(n / 4)`` of the
    smallest and as many of the largest (``scipy.stats.trim_mean(values, 0.25)``, as in
    ``rliable``). All entries count as one sample (flattened).

    Args:
        values: floats, an array or a tensor; at least one value.

    Raises:
        ValueError: naming ``values``, if it is empty, not numeric or not finite.

    Examples:
        >>> iqm([5.0, 1.0, 3.0, 2.0, 4.0, 100.0, 6.0, 7.0])  # keeps 3, 4, 5, 6
        4.5
        >>> iqm([1.0, 2.0, 9.0])  # fewer than four values: nothing is cut
        4.0
    """
    array = np.sort(_finite_array(values, "values").reshape(-1))
    if array.size == 0:
        raise ValueError("values is empty; expected at least one value")
    cut = array.size // 4
    return float(array[cut : array.size - cut].mean())
