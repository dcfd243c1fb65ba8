"""Ridge probes from frozen patch tokens to where objects are, on held-out scenes: the measure by
which an encoder's pretraining is chosen.

The target of a frame is an object's pixel centroid (x, y in [0, 1]) from the segmentation, for the
kinds that a task holds once (the cube, the peg, the socket, the tube of ``tube_cleaning`` and
``powder_transfer``, the brush, the spoon, the bowl), per camera. Two closed-form ridge probes:

- ``flat``: all patch tokens of the image concatenated (P x D), a position-specific linear map (what the
  demo's read-out module learns);
- ``shared``: one linear map, the same for every patch, from a token to the object's share of that
  patch's pixels; the centroid is the patches' centres weighted by the predicted shares. Content
  decides, not position: what cross-attention with prompt tokens as queries can use.

The ridge is fitted on the training scenes' frames and scored (R^2, mean of x and y) on held-out scenes.
"""

from __future__ import annotations

import numpy as np
import torch

from tvfdit.pretrain.kinds import KINDS

PROBED = {  # kind -> tasks in which exactly one object is of that kind
    "cube": ("transfer_cube",),
    "peg": ("insertion",),
    "socket": ("insertion",),
    "tube": ("tube_cleaning", "powder_transfer"),
    "brush": ("tube_cleaning",),
    "spoon": ("powder_transfer",),
    "bowl": ("powder_transfer",),
}
MIN_PIXELS = 4  # a frame counts for a kind when it shows at least this many of its pixels
LAMBDAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)


@torch.no_grad()
def patch_tokens(model, transform, rgb: np.ndarray, batch: int = 64) -> np.ndarray:
    """uint8 (F, S, S, 3) -> float32 (F, P, D): the frozen ViT's patch tokens (prefix tokens dropped)."""
    prefix = int(model.num_prefix_tokens)
    out = []
    for i in range(0, len(rgb), batch):
        x = torch.from_numpy(rgb[i : i + batch]).permute(0, 3, 1, 2)
        out.append(model.forward_features(transform(x))[:, prefix:].float().numpy())
    return np.concatenate(out)


def centroids(kinds: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(F, S, S) kinds -> ((F, 2) centroid x, y in [0, 1], (F,) bool whether the kind is seen)."""
    mask = kinds == KINDS.index(kind)
    n = mask.sum(axis=(1, 2))
    s = kinds.shape[1]
    coords = (np.arange(s) + 0.5) / s
    x = (mask.sum(axis=1) * coords).sum(axis=1) / np.maximum(n, 1)
    y = (mask.sum(axis=2) * coords).sum(axis=1) / np.maximum(n, 1)
    return np.stack([x, y], axis=1), n >= MIN_PIXELS


def patch_shares(kinds: np.ndarray, kind: str, patch: int = 16) -> np.ndarray:
    """(F, S, S) -> (F, P): the kind's share of each patch's pixels (row-major patches)."""
    f, s, _ = kinds.shape
    n = s // patch
    mask = (kinds == KINDS.index(kind)).reshape(f, n, patch, n, patch)
    return mask.mean(axis=(2, 4)).reshape(f, n * n)


def ridge_fit(
    x: np.ndarray, y: np.ndarray, lam: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Standardised ridge: ``(w, b, mu, sd)`` with ``y ~ ((x - mu) / sd) @ w + b``; solved in the dual
    when there are more features than samples."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    z = (x - mu) / sd
    b = y.mean(0)
    yc = y - b
    n, d = z.shape
    if d > n:
        w = z.T @ np.linalg.solve(z @ z.T + lam * np.eye(n), yc)
    else:
        w = np.linalg.solve(z.T @ z + lam * np.eye(d), z.T @ yc)
    return w, b, mu, sd


def ridge_predict(fit, x: np.ndarray) -> np.ndarray:
    w, b, mu, sd = fit
    return ((x - mu) / sd) @ w + b


def r2(y: np.ndarray, pred: np.ndarray) -> float:
    """R^2 of each column, averaged."""
    ss_res = ((y - pred) ** 2).sum(0)
    ss_tot = ((y - y.mean(0)) ** 2).sum(0)
    return float(np.mean(1.0 - ss_res / np.maximum(ss_tot, 1e-12)))


def _choose_lambda(x: np.ndarray, y: np.ndarray, groups: np.ndarray) -> float:
    """The lambda with the best R^2 on a fifth of the training scenes held back (by scene)."""
    scenes = np.unique(groups)
    val = np.isin(groups, scenes[::5] if len(scenes) >= 5 else scenes[:1])
    if val.all() or not val.any():
        return 1.0
    scores = [r2(y[val], ridge_predict(ridge_fit(x[~val], y[~val], lam), x[val])) for lam in LAMBDAS]
    return LAMBDAS[int(np.argmax(scores))]


def _shared_centroid(fit, tokens: np.ndarray, n: int) -> np.ndarray:
    """Predicted shares of every patch -> (F, 2) centroid of the patch centres weighted by them."""
    f, p, d = tokens.shape
    shares = np.clip(ridge_predict(fit, tokens.reshape(f * p, d)).reshape(f, p), 0, None)
    centre = (np.arange(n) + 0.5) / n
    cx, cy = np.tile(centre, n), np.repeat(centre, n)
    total = shares.sum(1) + 1e-6
    return np.stack([(shares * cx).sum(1) / total, (shares * cy).sum(1) / total], axis=1)


def probe(train: dict, held: dict, train_tokens: np.ndarray, held_tokens: np.ndarray,
          tasks: tuple[str, ...], cameras: tuple[str, ...], min_frames: int = 8) -> dict[str, dict[str, float]]:  # fmt: skip
    """``{"kind/camera": {"flat": R^2, "shared": R^2, "train": n, "heldout": n}}`` on the held-out
    frames, for each probed kind and camera with at least ``min_frames`` frames on both sides."""
    out: dict[str, dict[str, float]] = {}
    n = round(float(np.sqrt(train_tokens.shape[1])))
    for kind, kind_tasks in PROBED.items():
        ids = [tasks.index(t) for t in kind_tasks if t in tasks]
        for ci, cam in enumerate(cameras):
            sel = []
            for frames in (train, held):
                c, seen = centroids(frames["kinds"], kind)
                keep = seen & np.isin(frames["task"], ids) & (frames["camera"] == ci)
                sel.append((keep, c))
            (ktr, ctr), (khe, che) = sel
            if ktr.sum() < min_frames or khe.sum() < min_frames:
                continue
            groups = train["scene"][ktr]
            xtr, xhe = train_tokens[ktr].reshape(ktr.sum(), -1), held_tokens[khe].reshape(khe.sum(), -1)
            lam = _choose_lambda(xtr, ctr[ktr], groups)
            flat = r2(che[khe], ridge_predict(ridge_fit(xtr, ctr[ktr], lam), xhe))
            # shared: per-patch token -> the kind's share of the patch
            ttr, the = train_tokens[ktr], held_tokens[khe]
            d = ttr.shape[-1]
            str_ = patch_shares(train["kinds"][ktr], kind)
            lam_s = _choose_lambda(ttr.reshape(-1, d), str_.reshape(-1, 1), np.repeat(groups, ttr.shape[1]))
            fit = ridge_fit(ttr.reshape(-1, d), str_.reshape(-1, 1), lam_s)
            shared = r2(che[khe], _shared_centroid(fit, the, n))
            out[f"{kind}/{cam}"] = {
                "flat": round(flat, 4), "shared": round(shared, 4), "train": int(ktr.sum()), "heldout": int(khe.sum()),
            }  # fmt: skip
    return out


def summary(results: dict[str, dict[str, float]]) -> dict[str, float]:
    """Mean R^2 of each probe over the kinds and cameras probed."""
    if not results:
        return {}
    return {k: round(float(np.mean([r[k] for r in results.values()])), 4) for k in ("flat", "shared")}
