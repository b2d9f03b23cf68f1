"""Fine-tune EfficientNet-Lite0 (last blocks or all) + head in JAX on packed crops. Runs on GPU or CPU.

    python tools/effnet/ft_gpu.py PACK OUT FROM_BLOCK EPOCHS TAG [LR_BACKBONE]   (AUG=camera for CAMERA augmentation)
"""
import sys, time, math, json, os
from concurrent.futures import ThreadPoolExecutor
import numpy as np, cv2
sys.path.insert(0, os.getcwd())
import jax, jax.numpy as jnp
from geomdet.recognition import models, optim
from geomdet.recognition.layers import apply
from geomdet.recognition.augment import CAMERA, augment, AugmentConfig
from geomdet.recognition.optim import AdamConfig

PACK = sys.argv[1]; OUT = sys.argv[2]; FROM = int(sys.argv[3]); EPOCHS = int(sys.argv[4]); TAG = sys.argv[5]
LR_BB = float(sys.argv[6]) if len(sys.argv) > 6 else 3e-4
print(jax.devices(), flush=True)
d = np.load(f"{PACK}/data.npz")
jpg, off = d["jpg"], d["off"]
imgs = np.stack([cv2.cvtColor(cv2.imdecode(jpg[off[i]:off[i + 1]], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                 for i in range(len(off) - 1)])
lab, grp, classes = d["label"].astype(np.int32), d["group"], list(d["classes"])
tr = np.flatnonzero((grp == 0) | (grp == 2)); va = np.flatnonzero(grp == 1); ho = np.flatnonzero(grp == 3)
print("train", len(tr), "val", len(va), "ho", len(ho), flush=True)
b = np.load(f"{PACK}/backbone.npz")
bb = {}
for k in b.files:
    n, kk = k.split("/"); bb.setdefault(n, {})[kk] = jnp.asarray(b[k], jnp.float32)  # packs may store float16
C = len(classes)
bl = models.lite0_backbone_layers(); hl = models.effnet_head_layers(C)
layers = bl + hl
head = models.effnet_head_init(jax.random.PRNGKey(0), C)
def trainable(name):
    if name in ("fc1", "fc2", "head"): return True
    if name == "stem": return FROM <= -1
    return int(name.split(".")[0][1:]) >= FROM
params = {**bb, **head}
tp = {k: v for k, v in params.items() if trainable(k)}
fp = {k: v for k, v in params.items() if not trainable(k)}
print("trainable", sorted(tp, key=lambda s: (len(s), s))[:5], "...", len(tp), "of", len(params), flush=True)
hk = ("fc1", "fc2")
cfg_h, cfg_b = AdamConfig(lr=1e-3, weight_decay=1e-4), AdamConfig(lr=LR_BB, weight_decay=1e-5)

def loss_fn(tp, fp, x, y, rng):
    logits, _ = apply(layers, {**tp, **fp}, x, train=True, rng=rng)
    logp = jax.nn.log_softmax(logits)
    return -jnp.mean(jnp.take_along_axis(logp, y[:, None], 1)), logits

@jax.jit
def step(tp, fp, sh, sb, x, y, rng, scale, bscale):
    (loss, lg), g = jax.value_and_grad(loss_fn, has_aux=True)(tp, fp, x, y, rng)
    ph = {k: tp[k] for k in hk}; pb = {k: v for k, v in tp.items() if k not in hk}
    ph, sh = optim.update(ph, {k: g[k] for k in hk}, sh, cfg_h, scale)
    pb, sb = optim.update(pb, {k: g[k] for k in pb}, sb, cfg_b, scale * bscale)
    return {**ph, **pb}, sh, sb, loss, jnp.mean(jnp.argmax(lg, 1) == y)

@jax.jit
def fwd(tp, fp, x):
    return apply(layers, {**tp, **fp}, x)[0]

def evaluate(tp, idx):
    if len(idx) == 0:
        return 0.0, float("nan")
    out = []
    for i in range(0, len(idx), 256):
        out.append(np.asarray(fwd(tp, fp, jnp.asarray(imgs[idx[i:i + 256]].astype(np.float32)))))
    lg = np.concatenate(out); z = lg - lg.max(1, keepdims=True); lp = z - np.log(np.exp(z).sum(1, keepdims=True))
    return float(-lp[np.arange(len(idx)), lab[idx]].mean()), float((lg.argmax(1) == lab[idx]).mean())

sh = optim.init({k: tp[k] for k in hk}); sb = optim.init({k: v for k, v in tp.items() if k not in hk})
BS = 128; spe = len(tr) // BS; total = spe * EPOCHS; warm = 2 * spe  # head only for the first 2 epochs
rng = np.random.default_rng(0); key = jax.random.PRNGKey(1)
aug = CAMERA if os.environ.get("AUG") == "camera" else AugmentConfig()  # AUG=camera: real-camera effects too
pool = ThreadPoolExecutor(8)
def make(idx, seed):
    r = np.random.default_rng(seed); parts = np.array_split(idx, 8)
    xs = list(pool.map(lambda p: augment(imgs[p], np.random.default_rng([seed, int(p[0]) if len(p) else 0]), aug), parts))
    return np.concatenate(xs), lab[idx]
best = (math.inf, None, -1); hist = []; t = 0; t0 = time.time()
for ep in range(EPOCHS):
    order = rng.permutation(len(tr)); fut = pool.submit(make, tr[order[:BS]], ep * 10000)
    L, A = [], []
    for s in range(spe):
        x, y = fut.result()
        if s + 1 < spe: fut = pool.submit(make, tr[order[(s + 1) * BS:(s + 2) * BS]], ep * 10000 + s + 1)
        key, sub = jax.random.split(key)
        scale = 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t / total))
        tp, sh, sb, loss, acc = step(tp, fp, sh, sb, jnp.asarray(x), jnp.asarray(y), sub, jnp.float32(scale),
                                     jnp.float32(0.0 if t < warm else 1.0))
        L.append(float(loss)); A.append(float(acc)); t += 1
    vl, vacc = evaluate(tp, va); hl_, hacc = evaluate(tp, ho)
    hist.append(dict(epoch=ep + 1, loss=np.mean(L), acc=np.mean(A), val_loss=vl, val_acc=vacc, ho_loss=hl_, ho_acc=hacc,
                     t=round(time.time() - t0, 1)))
    print(hist[-1], flush=True)
    sel = vl + hl_
    if sel < best[0]: best = (sel, jax.tree_util.tree_map(np.asarray, tp), ep + 1)
tp = best[1]
full = {**jax.tree_util.tree_map(np.asarray, fp), **tp}
flat = {f"{k}/{kk}": np.asarray(v, np.float32) for k, dd in full.items() for kk, v in dd.items()}
bbk = [k for k in flat if not k.startswith("fc")]
half = len(bbk) // 2
np.savez(f"{OUT}/{TAG}_a.npz", **{k: flat[k] for k in bbk[:half]})
np.savez(f"{OUT}/{TAG}_b.npz", **{k: flat[k] for k in bbk[half:] + [k for k in flat if k.startswith("fc")]})
json.dump({"best_epoch": best[2], "history": hist, "from": FROM, "lr_bb": LR_BB}, open(f"{OUT}/{TAG}.json", "w"), default=float)
print("best", best[2], flush=True)
