"""`geomdet train DATASET --arch small|effnet --out MODEL_DIR`: train in JAX, calibrate open set, export ONNX.

Steps: stratified 80/20 split; ``small`` is trained end to end on augmented crops; ``effnet`` runs the frozen
EfficientNet-Lite0 backbone once over several augmented views of every training crop and trains the head on
those features. Early stopping keeps the parameters with the best validation loss. Class prototypes (mean unit
feature) and the open-set thresholds are computed on the held-out split, then backbone + head are exported as one
ONNX graph and checked against the JAX model.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .augment import AugmentConfig, augment
from .dataset import Sample, load_images, scan, split
from .modelfile import UNKNOWN, ModelInfo, OpenSetRule
from .models import ARCHS, EffnetConfig, SmallConfig
from .optim import AdamConfig
from .preprocess import PAPER_BORDER


@dataclass(frozen=True)
class TrainConfig:
    """arch: "small" or "effnet"; input_size: pixels (None: the arch default, 64 small / 128 effnet);
    epochs: maximum passes over the training split; batch_size: crops per step; lr: Adam step size (cosine
    decay to 5 % over ``epochs``); weight_decay: decoupled L2; patience: epochs without a better validation loss
    before stopping; val_fraction: held-out share (paper 0.2); views: effnet only, augmented views per training
    crop whose backbone features are precomputed; reject_quantile: share of held-out known crops the prototype
    cosine threshold may reject; calibration_views: views per held-out crop it is calibrated on (the clean crop +
    augmented ones, which stand in for the clutter of real scenes); min_prob: fixed floor on the size-gated top
    probability (the class must hold the majority; calibrating it rejected known objects in clutter and no more
    non-class objects); extent_percentile: class size ranges span these percentiles of the training crops'
    extents; extent_margin: metres the ranges are widened by; per_class_cosine: also calibrate one cosine
    threshold per class (same ``reject_quantile`` of that class's held-out crops) instead of one for all; seed: all
    randomness."""

    arch: str = "small"
    input_size: int | None = None
    epochs: int = 60
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    patience: int = 10
    val_fraction: float = 0.2
    views: int = 8
    reject_quantile: float = 0.01
    calibration_views: int = 4
    min_prob: float = 0.5
    extent_percentile: float = 1.0
    extent_margin: float = 0.01
    per_class_cosine: bool = False
    seed: int = 0


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, dynamic_ncols=True, leave=True)


def _batches(n: int, size: int):
    for i in range(0, n, size):
        yield slice(i, min(i + size, n))


def make_predict(layers, batch_size: int = 64):
    """Jitted inference over arrays of any length (padded to whole batches): x -> (logits, features) numpy."""
    import jax

    from .layers import apply

    f = jax.jit(lambda p, x: apply(layers, p, x))

    def predict(params, x: np.ndarray):
        outs_l, outs_f = [], []
        if len(x) == 0:
            lg, ft = f(params, np.zeros((batch_size,) + tuple(x.shape[1:]), np.float32))
            return np.asarray(lg)[:0], np.asarray(ft)[:0]
        for s in _batches(len(x), batch_size):
            xb = np.asarray(x[s], np.float32)
            pad = batch_size - len(xb)
            if pad:
                xb = np.concatenate([xb, np.zeros((pad,) + xb.shape[1:], np.float32)])
            lg, ft = f(params, xb)
            outs_l.append(np.asarray(lg)[: batch_size - pad])
            outs_f.append(np.asarray(ft)[: batch_size - pad])
        return np.concatenate(outs_l), np.concatenate(outs_f)

    return predict


def softmax(logits: np.ndarray) -> np.ndarray:
    z = logits - logits.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def fit(layers, params, x_train, y_train, x_val, y_val, cfg: TrainConfig, transform=None, progress=True,
        desc="train"):
    """Minimise softmax cross-entropy with AdamW; returns (best params by validation loss, history list).

    transform(batch, rng) -> float32 batch is applied to each training batch (augmentation); x_* are arrays.
    """
    import jax
    import jax.numpy as jnp

    from . import optim
    from .layers import apply

    adam = AdamConfig(lr=cfg.lr, weight_decay=cfg.weight_decay)

    def loss_fn(p, x, y, rng):
        logits, _ = apply(layers, p, x, train=True, rng=rng)
        logp = jax.nn.log_softmax(logits)
        return -jnp.mean(jnp.take_along_axis(logp, y[:, None], axis=1)), logits

    @jax.jit
    def step(p, state, x, y, rng, lr_scale):
        (loss, logits), g = jax.value_and_grad(loss_fn, has_aux=True)(p, x, y, rng)
        p, state = optim.update(p, g, state, adam, lr_scale)
        return p, state, loss, jnp.mean(jnp.argmax(logits, axis=1) == y)

    predict = make_predict(layers, cfg.batch_size)
    rng_np = np.random.default_rng(cfg.seed)
    key = jax.random.PRNGKey(cfg.seed)
    state = optim.init(params)
    bs = min(cfg.batch_size, len(x_train))
    steps_per_epoch = max(1, len(x_train) // bs)
    total = steps_per_epoch * cfg.epochs
    best = (math.inf, params, -1)
    history = []
    bar = _progress(total, desc, progress)
    stale = 0
    t = 0
    for epoch in range(cfg.epochs):
        order = rng_np.permutation(len(x_train))
        losses, accs = [], []
        for b in range(steps_per_epoch):
            idx = order[b * bs:(b + 1) * bs]
            xb = x_train[idx]
            xb = transform(xb, rng_np) if transform is not None else np.asarray(xb, np.float32)
            key, sub = jax.random.split(key)
            scale = 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t / max(1, total)))
            params, state, loss, acc = step(params, state, jnp.asarray(xb), jnp.asarray(y_train[idx]), sub,
                                            jnp.float32(scale))
            losses.append(float(loss))
            accs.append(float(acc))
            t += 1
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, loss=f"{np.mean(losses):.3f}", acc=f"{np.mean(accs):.3f}",
                            val_acc=f"{history[-1]['val_acc']:.3f}" if history else "-")
        if len(x_val):
            logits, _ = predict(params, x_val)
            logp = np.log(np.clip(softmax(logits), 1e-12, 1))
            val_loss = float(-np.mean(logp[np.arange(len(y_val)), y_val]))
            val_acc = float(np.mean(np.argmax(logits, 1) == y_val))
        else:
            val_loss, val_acc = float(np.mean(losses)), float(np.mean(accs))
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), "acc": float(np.mean(accs)),
                        "val_loss": val_loss, "val_acc": val_acc})
        bar.set_postfix(epoch=epoch + 1, loss=f"{np.mean(losses):.3f}", acc=f"{np.mean(accs):.3f}",
                        val_acc=f"{val_acc:.3f}")
        if val_loss < best[0] - 1e-4:
            best, stale = (val_loss, params, epoch + 1), 0
        else:
            stale += 1
            if stale >= cfg.patience:
                break
    bar.close()
    return best[1], history, best[2]


def prototypes(features: np.ndarray, labels: np.ndarray, n_classes: int) -> np.ndarray:
    """(C, D) unit mean of unit features per class (zeros for a class without samples)."""
    unit = features / np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-12)
    out = np.zeros((n_classes, features.shape[1]), np.float32)
    for c in range(n_classes):
        sel = unit[labels == c]
        if len(sel):
            m = sel.mean(axis=0)
            out[c] = m / max(np.linalg.norm(m), 1e-12)
    return out


def cosines(features: np.ndarray, protos: np.ndarray) -> np.ndarray:
    unit = features / np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-12)
    return unit @ protos.T


def extent_ranges(samples: list[Sample], labels: np.ndarray, classes: list[str], percentile: float = 1.0) -> dict:
    """Per class, the (``percentile``, 100 - ``percentile``) percentiles of the crops' table-frame extents (larger
    side, smaller side, height; metres): the range minus the rare proposal that merged with a neighbour."""
    from .classifier import table_extent

    out = {}
    for c, name in enumerate(classes):
        ext = [table_extent(samples[i].meta["extent"]) for i in np.flatnonzero(labels == c)
               if len(samples[i].meta.get("extent") or []) == 3]
        if ext:
            lo, hi = np.percentile(np.asarray(ext), [percentile, 100 - percentile], axis=0)
            out[name] = (tuple(float(x) for x in lo), tuple(float(x) for x in hi))
    return out


def calibrate(probs: np.ndarray, cos: np.ndarray, quantile: float) -> float:
    """The min_cosine threshold that keeps all but ``quantile`` of the held-out known crops, given their
    (size-gated) class probabilities and prototype cosines; rows that no class fits by size are left out."""
    fits = probs.sum(axis=1) > 0
    if not fits.any():
        return -1.0
    k = np.argmax(probs[fits], axis=1)
    return float(np.quantile(cos[fits][np.arange(len(k)), k], quantile))


def calibrate_per_class(probs: np.ndarray, cos: np.ndarray, classes, quantile: float, min_count: int = 20) -> dict:
    """Per class, the cosine threshold that keeps all but ``quantile`` of the held-out known crops the (size-gated)
    rule names that class: class -> threshold, for the classes named at least ``min_count`` times (the others
    keep the global threshold)."""
    fits = probs.sum(axis=1) > 0
    k = np.argmax(probs, axis=1)
    out = {}
    for c, name in enumerate(classes):
        sel = fits & (k == c)
        if sel.sum() >= min_count:
            out[name] = float(np.quantile(cos[sel, c], quantile))
    return out


def _extent_of(sample: Sample):
    e = sample.meta.get("extent")
    return e if isinstance(e, list) and len(e) == 3 else None


def _dataset_border(samples: list[Sample]) -> float:
    borders = {round(float(s.meta["border"]), 4) for s in samples if "border" in s.meta}
    if len(borders) > 1:
        raise ValueError(f"the dataset mixes crop borders {sorted(borders)}; collect every class with one border")
    return borders.pop() if borders else PAPER_BORDER


def _fit_small(images, labels, tr, va, n_classes, size, cfg: TrainConfig, weights, progress):
    """Train the small CNN end to end on augmented crops. Returns (layers, params, train embeddings,
    held_out(augmented) -> (logits, embeddings), history, best epoch, arch config)."""
    import jax

    from . import models

    scfg = replace(SmallConfig(), input_size=size)
    aug, rng_cal = AugmentConfig(), np.random.default_rng(cfg.seed + 1)
    layers = models.small_layers(n_classes, scfg)
    params = models.small_init(jax.random.PRNGKey(cfg.seed), n_classes, scfg)
    params, history, best_epoch = fit(layers, params, images[tr], labels[tr], images[va].astype(np.float32),
                                      labels[va], cfg, transform=lambda x, r: augment(x, r, aug), progress=progress)
    predict = make_predict(layers, cfg.batch_size)
    _, f_train = predict(params, images[tr].astype(np.float32))

    def held_out(augmented: bool):
        return predict(params, augment(images[va], rng_cal, aug) if augmented else images[va].astype(np.float32))

    return layers, params, f_train, held_out, history, best_epoch, asdict(scfg)


def _fit_effnet(images, labels, tr, va, n_classes, size, cfg: TrainConfig, weights, progress):
    """Run the frozen EfficientNet-Lite0 over clean + ``cfg.views`` augmented views of the training crops, train
    the head on the features. Returns what ``_fit_small`` does, for backbone + head."""
    import jax

    from . import models

    ecfg = replace(EffnetConfig(), input_size=size)
    aug, rng = AugmentConfig(), np.random.default_rng(cfg.seed)
    backbone, _ = models.load_lite0(weights)
    bb_layers = models.lite0_backbone_layers()
    bb_predict = make_predict(bb_layers, 32)

    def backbone_features(x: np.ndarray, views: int, augmented: bool, desc: str) -> np.ndarray:
        out = []
        bar = _progress(views * len(x), desc, progress)
        for _ in range(views):
            for s in _batches(len(x), 256):
                xb = augment(x[s], rng, aug) if augmented else x[s].astype(np.float32)
                out.append(bb_predict(backbone, xb)[0])
                bar.update(len(xb))
        bar.close()
        return np.concatenate(out) if out else np.zeros((0, models.LITE0_FEATURES), np.float32)

    f_val = backbone_features(images[va], 1, False, "features (val)")
    f_clean = backbone_features(images[tr], 1, False, "features (train)")
    f_aug = backbone_features(images[tr], cfg.views, True, f"features (train x{cfg.views} augmented)")
    x_tr = np.concatenate([f_clean, f_aug])
    y_tr = np.concatenate([labels[tr], np.tile(labels[tr], cfg.views)])
    head_layers = models.effnet_head_layers(n_classes, ecfg)
    head = models.effnet_head_init(jax.random.PRNGKey(cfg.seed), n_classes, ecfg)
    head, history, best_epoch = fit(head_layers, head, x_tr, y_tr, f_val, labels[va], cfg, progress=progress,
                                    desc="train head")
    head_predict = make_predict(head_layers, 256)
    _, f_train = head_predict(head, f_clean)

    def held_out(augmented: bool):
        return head_predict(head, backbone_features(images[va], 1, True, "features (val, augmented)")
                            if augmented else f_val)

    return bb_layers + head_layers, {**backbone, **head}, f_train, held_out, history, best_epoch, asdict(ecfg)


def train(dataset: str | Path, out: str | Path, cfg: TrainConfig = TrainConfig(), weights: str | Path | None = None,
          progress: bool = True, log=print) -> dict:
    """Train, calibrate, export. Returns the report stored under ``training`` in labels.json."""
    from .classifier import decide, gate
    from .layers import to_numpy
    from .modelfile import write
    from .onnx_export import build_model

    if cfg.arch not in ARCHS:
        raise ValueError(f"arch must be one of {ARCHS}, got {cfg.arch!r}")
    t0 = time.time()
    all_samples = scan(dataset)
    samples = [s for s in all_samples if s.label != UNKNOWN]
    unknown = [s for s in all_samples if s.label == UNKNOWN]
    classes = sorted({s.label for s in samples})
    if len(classes) < 2:
        raise ValueError(f"need at least 2 classes to train, found {classes} in {dataset}")
    size = cfg.input_size or (SmallConfig().input_size if cfg.arch == "small" else EffnetConfig().input_size)
    border = _dataset_border(samples)
    labels = np.asarray([classes.index(s.label) for s in samples])
    log(f"{len(samples)} crops of {len(classes)} classes" + (f", {len(unknown)} unknown" if unknown else "")
        + f"; input {size}x{size}, border {border}")
    images = load_images(samples, size)
    tr, va = split(labels, cfg.val_fraction, cfg.seed)

    fitter = _fit_small if cfg.arch == "small" else _fit_effnet
    fitted = fitter(images, labels, tr, va, len(classes), size, cfg, weights, progress)
    full_layers, full_params, f_train, held_out, history, best_epoch, arch_cfg = fitted

    # open-set calibration on the held-out split: clean and augmented views
    protos = prototypes(f_train, labels[tr], len(classes))
    rule = OpenSetRule(extent_margin=cfg.extent_margin, extents=extent_ranges(
        [samples[i] for i in tr], labels[tr], classes, cfg.extent_percentile))
    val_ext = [_extent_of(samples[i]) for i in va]
    lg_val, f_val_emb = held_out(False)
    p_val, c_val = softmax(lg_val), cosines(f_val_emb, protos)
    p_cal, c_cal = [p_val], [c_val]
    for _ in range(max(0, cfg.calibration_views - 1)):
        lg, ft = held_out(True)
        p_cal.append(softmax(lg))
        c_cal.append(cosines(ft, protos))
    gated_cal, cos_cal = gate(classes, rule, np.concatenate(p_cal), val_ext * len(p_cal)), np.concatenate(c_cal)
    min_cos = calibrate(gated_cal, cos_cal, cfg.reject_quantile)
    class_cos = calibrate_per_class(gated_cal, cos_cal, classes, cfg.reject_quantile) if cfg.per_class_cosine else {}
    rule = replace(rule, min_prob=cfg.min_prob, min_cosine=min_cos, class_cosine=class_cos)
    pred = np.argmax(p_val, axis=1)
    decided = decide(classes, rule, p_val, c_val, val_ext)
    kept = np.asarray([lab == classes[y] for (lab, _, _), y in zip(decided, labels[va])], bool)
    report = {"arch": cfg.arch, "arch_config": arch_cfg, "train_config": asdict(cfg), "n_train": int(len(tr)),
              "n_val": int(len(va)), "best_epoch": int(best_epoch), "epochs_run": len(history),
              "val_acc": float(np.mean(pred == labels[va])) if len(va) else None,
              "val_known_acc_with_rejection": float(np.mean(kept)) if len(va) else None,
              "history": history[-5:]}

    # export and check the graph against JAX on held-out crops
    import onnxruntime as ort

    full_np = to_numpy(full_params)
    onnx_model = build_model(full_layers, full_np, size, protos,
                             doc=f"geomdet {cfg.arch} classifier; classes: {', '.join(classes)}")
    blob = onnx_model.SerializeToString()
    check = images[va[:16]] if len(va) else images[:16]
    sess = ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
    probs_onnx, cos_onnx = sess.run(["probs", "cosine"], {"image": check.astype(np.float32)})
    lg_jax, ft_jax = make_predict(full_layers, 16)(full_params, check.astype(np.float32))
    report["onnx_max_abs_diff"] = float(max(np.abs(probs_onnx - softmax(lg_jax)).max(),
                                            np.abs(cos_onnx - cosines(ft_jax, protos)).max()))
    if unknown:
        u_imgs = load_images(unknown, size)
        pu, cu = sess.run(["probs", "cosine"], {"image": u_imgs.astype(np.float32)})
        report["unknown_flagged_appearance_only"] = float(np.mean([not k for _, _, k in
                                                                   decide(classes, rule, pu, cu, None)]))
        ext = [_extent_of(s) for s in unknown]
        if any(e is not None for e in ext):
            res = decide(classes, rule, pu, cu, ext)
            report["unknown_flagged_with_extent"] = float(np.mean([not k for _, _, k in res]))
    report["train_seconds"] = round(time.time() - t0, 1)
    info = ModelInfo(cfg.arch, tuple(classes), size, border,
                     tuple(float(x) for x in full_layers[0].mean), tuple(float(x) for x in full_layers[0].std),
                     rule, training=report)
    write(out, info, blob)
    return report
