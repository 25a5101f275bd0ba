"""Independent references for crates/scipad-eval's depth protocols (run by tests/depth_crosscheck.rs).

Usage: python3 depth_reference.py COMMAND OUT_DIR [SEED]

  resize     random float32 images and their cv2.resize (INTER_LINEAR, INTER_NEAREST)
  kitti      gt_depths.npz (object array, np.savez_compressed) + disp.npy and the metrics of a
             straightforward port of Monodepth2's evaluate() loop (eigen and eigen_benchmark)
  make3d     a Test134-like tree (.mat via scipy.io.savemat) + disp.npy and Godard's Make3D loop
  check_npz  verify the files Rust wrote in OUT_DIR with np.load(allow_pickle=True)

Needs: numpy, opencv-python-headless, scipy.

OpenCV wheels for x86 are built with Intel IPP, and cv2.resize(INTER_LINEAR) on float32 images
with two or more rows then runs IPP's resize instead of resize.cpp's generic code; IPP's
coefficients differ by up to ~1e-4 relative. The references are computed with
cv2.ipp.setUseIPP(False) (OpenCV's own algorithm, which the Rust port reproduces bit for bit);
the IPP results are written alongside ("*_ipp") so the tests can report the gap.
"""
import json
import os
import sys

import numpy as np


def save_json(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f)


# ---------------------------------------------------------------- resize

def cmd_resize(out, rng):
    import cv2
    cases = [
        ((192, 640), (375, 1242)),
        ((192, 640), (370, 1224)),
        ((7, 5), (13, 11)),
        ((13, 11), (7, 5)),
        ((8, 12), (4, 6)),  # exact 2x down
        ((6, 10), (6, 10)),  # identity
        ((1, 9), (3, 17)),
        ((9, 1), (4, 1)),
        ((31, 47), (100, 3)),
        ((100, 120), (33, 77)),
    ]
    meta = []
    for i, ((sh, sw), (dh, dw)) in enumerate(cases):
        src = rng.uniform(0.01, 1.0, size=(sh, sw)).astype(np.float32)
        np.save(os.path.join(out, f"src_{i}.npy"), src)
        cv2.ipp.setUseIPP(False)
        np.save(os.path.join(out, f"lin_{i}.npy"), cv2.resize(src, (dw, dh)))
        cv2.ipp.setUseIPP(True)
        np.save(os.path.join(out, f"lin_ipp_{i}.npy"), cv2.resize(src, (dw, dh)))
        np.save(os.path.join(out, f"nn_{i}.npy"),
                cv2.resize(src, (dw, dh), interpolation=cv2.INTER_NEAREST))
        meta.append([sh, sw, dh, dw])
    save_json(os.path.join(out, "cases.json"), meta)


# ---------------------------------------------------------------- KITTI (Monodepth2 loop)

def compute_errors(gt, pred):
    thresh = np.maximum((gt / pred), (pred / gt))
    a1 = (thresh < 1.25).mean()
    a2 = (thresh < 1.25 ** 2).mean()
    a3 = (thresh < 1.25 ** 3).mean()
    rmse = np.sqrt(((gt - pred) ** 2).mean())
    rmse_log = np.sqrt(((np.log(gt) - np.log(pred)) ** 2).mean())
    abs_rel = np.mean(np.abs(gt - pred) / gt)
    sq_rel = np.mean(((gt - pred) ** 2) / gt)
    return abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3


def monodepth2_eval(pred_disps, gt_depths, split, median_scaling):
    import cv2
    MIN_DEPTH, MAX_DEPTH = 1e-3, 80
    errors, ratios = [], []
    for i in range(pred_disps.shape[0]):
        gt_depth = gt_depths[i]
        gt_height, gt_width = gt_depth.shape[:2]
        pred_disp = cv2.resize(pred_disps[i], (gt_width, gt_height))
        pred_depth = 1 / pred_disp
        if split == "eigen":
            mask = np.logical_and(gt_depth > MIN_DEPTH, gt_depth < MAX_DEPTH)
            crop = np.array([0.40810811 * gt_height, 0.99189189 * gt_height,
                             0.03594771 * gt_width, 0.96405229 * gt_width]).astype(np.int32)
            crop_mask = np.zeros(mask.shape)
            crop_mask[crop[0]:crop[1], crop[2]:crop[3]] = 1
            mask = np.logical_and(mask, crop_mask)
        else:
            mask = gt_depth > 0
        pred_depth = pred_depth[mask]
        gt_depth = gt_depth[mask]
        pred_depth *= 1.0
        if median_scaling:
            ratio = np.median(gt_depth) / np.median(pred_depth)
            ratios.append(ratio)
            pred_depth *= ratio
        pred_depth[pred_depth < MIN_DEPTH] = MIN_DEPTH
        pred_depth[pred_depth > MAX_DEPTH] = MAX_DEPTH
        errors.append(compute_errors(gt_depth, pred_depth))
    res = {"mean": np.array(errors).mean(0).tolist(),
           "per_image": np.array(errors).astype(np.float64).tolist()}
    if median_scaling:
        ratios = np.array(ratios)
        med = np.median(ratios)
        res["ratio_med"] = float(med)
        res["ratio_std"] = float(np.std(ratios / med))
        res["ratios"] = ratios.astype(np.float64).tolist()
    return res


def cmd_kitti(out, rng):
    sizes = [(375, 1242), (370, 1224), (374, 1238), (376, 1241), (375, 1242), (60, 200),
             (375, 1242), (370, 1226)]
    gts = []
    for h, w in sizes:
        g = np.zeros((h, w), np.float32)
        m = rng.random((h, w)) < 0.05
        g[m] = rng.uniform(0.5, 90.0, size=m.sum()).astype(np.float32)
        gts.append(g)
    obj = np.empty(len(gts), dtype=object)
    for i, g in enumerate(gts):
        obj[i] = g
    np.savez_compressed(os.path.join(out, "gt_depths.npz"), data=obj)
    disp = rng.uniform(0.01, 1.0, size=(len(gts), 192, 640)).astype(np.float32)
    np.save(os.path.join(out, "disp.npy"), disp)
    gt_depths = np.load(os.path.join(out, "gt_depths.npz"), fix_imports=True,
                        encoding="latin1", allow_pickle=True)["data"]
    import cv2
    res = {}
    for ipp in [False, True]:
        cv2.ipp.setUseIPP(ipp)
        for split in ["eigen", "eigen_benchmark"]:
            for ms in [True, False]:
                key = f"{split}_{'median' if ms else 'nomedian'}" + ("_ipp" if ipp else "")
                res[key] = monodepth2_eval(disp, gt_depths, split, ms)
    save_json(os.path.join(out, "kitti.json"), res)


# ---------------------------------------------------------------- Make3D (Godard's loop)

def make3d_errors(gt, pred):
    rmse = np.sqrt(((gt - pred) ** 2).mean())
    rmse_log10 = np.sqrt(((np.log10(gt) - np.log10(pred)) ** 2).mean())
    log10 = np.mean(np.abs(np.log10(gt) - np.log10(pred)))
    abs_rel = np.mean(np.abs(gt - pred) / gt)
    sq_rel = np.mean(((gt - pred) ** 2) / gt)
    return abs_rel, sq_rel, rmse, log10, rmse_log10


def cmd_make3d(out, rng):
    import cv2
    import scipy.io
    os.makedirs(os.path.join(out, "Test134"), exist_ok=True)
    os.makedirs(os.path.join(out, "Gridlaserdata"), exist_ok=True)
    names = ["a-1", "b-2", "c-3", "d-4", "e-5"]
    depths_gt = []
    for k, name in enumerate(names):
        grid = rng.uniform(-5, 5, size=(55, 305, 4))
        d = rng.uniform(1.0, 85.0, size=(55, 305))
        d[rng.random((55, 305)) < 0.1] = 0.0
        grid[:, :, 3] = d
        scipy.io.savemat(os.path.join(out, "Gridlaserdata", f"depth_sph_corr-{name}.mat"),
                         {"Position3DGrid": grid, "other": np.arange(3.0)},
                         do_compression=(k % 2 == 1))
        open(os.path.join(out, "Test134", f"img-{name}.jpg"), "wb").close()
        mat = scipy.io.loadmat(os.path.join(out, "Gridlaserdata", f"depth_sph_corr-{name}.mat"))
        depths_gt.append(mat["Position3DGrid"][:, :, 3])
    depths_gt_cropped = [x[(55 - 21) // 2:(55 + 21) // 2, :] for x in depths_gt]
    pred_disps = rng.uniform(0.01, 1.0, size=(len(names), 192, 640)).astype(np.float32)
    np.save(os.path.join(out, "disp.npy"), pred_disps)
    res = {}
    for ms in [True, False]:
        errors = []
        for i in range(len(names)):
            depth_gt = depths_gt_cropped[i]
            depth_pred = 1 / pred_disps[i]
            depth_pred = cv2.resize(depth_pred, depth_gt.shape[::-1],
                                    interpolation=cv2.INTER_NEAREST)
            mask = np.logical_and(depth_gt > 0, depth_gt < 70)
            depth_gt = depth_gt[mask]
            depth_pred = depth_pred[mask]
            if ms:
                depth_pred *= np.median(depth_gt) / np.median(depth_pred)
            depth_pred[depth_pred > 70] = 70
            errors.append(make3d_errors(depth_gt, depth_pred))
        res["median" if ms else "nomedian"] = np.mean(errors, 0).tolist()
    res["gt_cropped_first_row"] = depths_gt_cropped[0][0].tolist()
    save_json(os.path.join(out, "make3d.json"), res)


# ---------------------------------------------------------------- Rust-written files

def rust_value(i, r, c):
    return np.float32(i * 1000.0 + r * 0.5 + c * 0.25)


def cmd_check_npz(out, _rng):
    shapes = json.load(open(os.path.join(out, "shapes.json")))
    data = np.load(os.path.join(out, "rust_gt.npz"), allow_pickle=True)["data"]
    assert data.dtype == object and data.shape == (len(shapes),), (data.dtype, data.shape)
    for i, (h, w) in enumerate(shapes):
        a = data[i]
        assert a.dtype == np.float32 and a.shape == (h, w), (i, a.dtype, a.shape)
        r, c = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        want = (i * 1000.0 + r * 0.5 + c * 0.25).astype(np.float32)
        assert np.array_equal(a, want), i
    reg = np.load(os.path.join(out, "rust_regular.npz"))["data"]
    assert reg.dtype == np.float32 and reg.shape == (2, 3, 4), (reg.dtype, reg.shape)
    assert np.array_equal(reg.ravel(), np.arange(24, dtype=np.float32) * 0.5)
    npy = np.load(os.path.join(out, "rust_disp.npy"))
    assert npy.dtype == np.float32 and npy.shape == (3, 2, 5), (npy.dtype, npy.shape)
    assert np.array_equal(npy.ravel(), np.arange(30, dtype=np.float32) / 7)
    print("ok")


def main():
    cmd, out = sys.argv[1], sys.argv[2]
    seed = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    rng = np.random.default_rng(seed)
    {"resize": cmd_resize, "kitti": cmd_kitti, "make3d": cmd_make3d,
     "check_npz": cmd_check_npz}[cmd](out, rng)


if __name__ == "__main__":
    main()
