"""A JPEG reference's error at the fit's own target samples, in parts, against the fit's error model
(issue 19: what the block model leaves out, measured before it is modelled).

    python benchmarks/jpeg_error_parts.py FAMILY:SEED:FORMAT [...]     # e.g. outside-fog:2:jpeg85

Builds benchmarks/references.py's case (its truth's render, the EXR and the JPEG) in
/tmp/wt19/case_FAMILY_SEED, reads the JPEG as the fit does (images.read_target, Problem) and takes
the target's samples through the fit's sampler. The measured error (the decoded file's samples minus
the float display's the file was made from) in parts: the input's rounding to 8 bits; the chroma
4:2:0 resampling (the 8-bit input through a box 2x2 down and libjpeg's triangle up, against itself);
the rest, "quantisation" (the coefficients' rounding and the decoder's to 8 bits). Against the model
(Problem.jpeg_error's planes plus its white rounding, pixel_noise): each part's RMS per sample, and
the error of each pattern's mean sample over the model's sigma for that mean (per RGB channel, then
per YCbCr plane against that plane's model). A model that holds gives pattern-mean z of RMS near 1.
"""
import sys, pathlib
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import numpy as np
import references as R
from usdfog import images
from usdfog.fit.problem import Problem, _weight_matrices
from usdfog.patterns import Sampler
from usdfog.usd.read import read_fit_settings, read_stage
from usdfog.usd.stage import open_stage
from usdfog.render import Renderer
from usdfog.usd.read import read_scene
M = np.array([[0.299,0.587,0.114],[-0.168736,-0.331264,0.5],[0.5,-0.418688,-0.081312]])
def K(img):
    H, W, _ = img.shape
    ycc = img @ M.T; out = ycc.copy()
    for c in (1, 2):
        p = np.pad(ycc[..., c], ((0, H % 2), (0, W % 2)), mode="edge")
        down = p.reshape(p.shape[0]//2, 2, p.shape[1]//2, 2).mean(axis=(1, 3))
        def up(a, axis):
            n = a.shape[axis]
            prev = np.take(a, np.clip(np.arange(n)-1, 0, n-1), axis=axis); nxt = np.take(a, np.clip(np.arange(n)+1, 0, n-1), axis=axis)
            st = np.stack([0.75*a+0.25*prev, 0.75*a+0.25*nxt], axis=axis+1); sh = list(a.shape); sh[axis] *= 2
            return st.reshape(sh)
        out[..., c] = up(up(down, 0), 1)[:H, :W]
    return out @ np.linalg.inv(M).T
for spec in sys.argv[1:]:
    family, seed, fmt = spec.split(":"); seed = int(seed)
    folder = pathlib.Path(f"/tmp/wt19/case_{family}_{seed}")
    paths = R.build(folder, R.draw(family, seed), ("exr", fmt))
    linear = images.read_exr(paths["targets"]["exr"])
    truth = images.display_encode(linear).astype(np.float64)
    truth = np.clip(truth, 0, 1)
    eight = np.round(truth * 255) / 255
    composed = open_stage(paths["stage"]); settings = read_fit_settings(composed); scene = read_stage(composed)
    target = images.read_target(paths["targets"][fmt])
    problem = Problem(scene, settings, target)
    sampler = Sampler.build(problem.target_points, target.size, problem.filter)
    S = lambda img: sampler.sample(img)
    dec = target.display.astype(np.float64)
    parts = {"total": S(dec) - S(truth), "input rounding": S(eight) - S(truth),
             "resampling": S(K(eight)) - S(eight), "quantisation": S(dec) - S(K(eight))}
    # model covariance per channel (N, N): planes' K with their colours, plus white rounding
    luma, chroma = _weight_matrices(sampler)
    white = (problem.pixel_noise ** 2) * (chroma @ chroma.T).toarray()
    C = [sum(col[c] ** 2 * Kp for col, Kp in problem.jpeg_error) + white for c in range(3)]
    owner = problem.owner
    print(f"== {family} s{seed} {fmt}: {len(owner)} samples, {len(problem.patterns)} patterns; rms (1/255) per part:",
          ", ".join(f"{k} {255*np.sqrt(np.mean(v**2)):.3f}" for k, v in parts.items()),
          f"| model rms {255*np.sqrt(np.mean([np.mean(np.diag(c)) for c in C])):.3f}")
    # pattern means: measured over predicted sigma, per part
    rows = []
    for k in range(len(problem.patterns)):
        m = owner == k; n = m.sum(); one = np.ones(n) / n
        sig = [np.sqrt(one @ C[c][np.ix_(m, m)] @ one) for c in range(3)]
        rows.append([[parts[p][m, c].mean() / sig[c] for c in range(3)] for p in parts])
    rows = np.array(rows)   # (patterns, parts, 3)
    for i, p in enumerate(parts):
        print(f"   {p:15s} pattern means' z: RMS {np.sqrt(np.mean(rows[:, i]**2)):.2f}  max {np.abs(rows[:, i]).max():.2f}")
    # per plane (YCbCr of the sample errors) against each plane's model, pattern means
    q = parts["quantisation"] @ M.T; tot = parts["total"] @ M.T
    names = ["Y", "Cb", "Cr"]
    Wp = [white * (M[i] @ M[i]) for i in range(3)]
    for i, (col, Kp) in enumerate(problem.jpeg_error):
        Ci = Kp + Wp[i]
        zs, zt, kinds = [], [], []
        for k in range(len(problem.patterns)):
            m = owner == k; n = m.sum(); one = np.ones(n) / n
            s = np.sqrt(one @ Ci[np.ix_(m, m)] @ one)
            zs.append(q[m, i].mean() / s); zt.append(tot[m, i].mean() / s); kinds.append(problem.patterns[k].kind)
        per = np.sqrt(np.mean(q[:, i] ** 2) / np.mean(np.diag(Ci)))
        print(f"   plane {names[i]}: per-sample meas/model sd {per:.2f}; pattern means z (quant) " + " ".join(f"{kd[0]}{z:+.1f}" for kd, z in zip(kinds, zs)) + " | total " + " ".join(f"{z:+.1f}" for z in zt))
