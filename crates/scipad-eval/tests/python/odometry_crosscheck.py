#!/usr/bin/env python3
"""Independent reference for scipad-eval's KITTI odometry metrics.

Usage: odometry_crosscheck.py GT.txt PRED.txt ALIGN   (ALIGN: none | scale | 6dof | 7dof)
Prints one JSON object on stdout.

- Alignment (6dof/7dof), ATE and RPE come from evo (evo.core.geometry.umeyama_alignment via
  PosePath3D.align, metrics.APE / metrics.RPE), applied the way kitti-odom-eval applies them:
  both trajectories re-based to their first frame, then the prediction aligned on positions.
- The segment errors (e_t, e_r) are a plain numpy port of the KITTI devkit's
  evaluate_odometry.cpp (trajectoryDistances, lastFrameFromSegmentLength,
  calcSequenceErrors, rotationError, translationError), written from the C++ logic.
- rpe_rot_deg_devkit: kitti-odom-eval's compute_RPE angle (acos of the trace), numpy.
- The 5-frame snippet ATE follows SfMLearner/Monodepth2's compute_ate, both with positions
  relative to each snippet's first frame and with Monodepth2's chaining of local poses.
"""
import json
import sys

import numpy as np
from evo.core import geometry, metrics
from evo.core.trajectory import PosePath3D

LENGTHS = [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0]
STEP_SIZE = 10


def load_poses(path):
    rows = np.loadtxt(path, ndmin=2)
    n = rows.shape[0]
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :4] = rows.reshape(n, 3, 4)
    return poses


# ---- KITTI devkit, evaluate_odometry.cpp -------------------------------------------------
def trajectory_distances(poses):
    dist = [0.0]
    for i in range(1, len(poses)):
        d = poses[i - 1][:3, 3] - poses[i][:3, 3]
        dist.append(dist[i - 1] + float(np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)))
    return dist


def last_frame_from_segment_length(dist, first_frame, length):
    for i in range(first_frame, len(dist)):
        if dist[i] > dist[first_frame] + length:
            return i
    return -1


def rotation_error(pose_error):
    a, b, c = pose_error[0, 0], pose_error[1, 1], pose_error[2, 2]
    d = 0.5 * (a + b + c - 1.0)
    return float(np.arccos(max(min(d, 1.0), -1.0)))


def translation_error(pose_error):
    return float(np.linalg.norm(pose_error[:3, 3]))


def calc_sequence_errors(poses_gt, poses_result):
    errs = []  # (first_frame, r_err, t_err, len)
    dist = trajectory_distances(poses_gt)
    for first_frame in range(0, len(poses_gt), STEP_SIZE):
        for length in LENGTHS:
            last_frame = last_frame_from_segment_length(dist, first_frame, length)
            if last_frame == -1:
                continue
            pose_delta_gt = np.linalg.inv(poses_gt[first_frame]) @ poses_gt[last_frame]
            pose_delta_result = np.linalg.inv(poses_result[first_frame]) @ poses_result[last_frame]
            pose_error = np.linalg.inv(pose_delta_result) @ pose_delta_gt
            errs.append((first_frame, rotation_error(pose_error) / length,
                         translation_error(pose_error) / length, length))
    return errs


# ---- SfMLearner / Monodepth2 snippet ATE --------------------------------------------------
def compute_ate(gtruth_xyz, pred_xyz):
    pred_xyz = pred_xyz + (gtruth_xyz[0] - pred_xyz[0])[None, :]
    scale = np.sum(gtruth_xyz * pred_xyz) / np.sum(pred_xyz ** 2)
    err = pred_xyz * scale - gtruth_xyz
    return float(np.sqrt(np.sum(err ** 2)) / gtruth_xyz.shape[0])


def dump_xyz(local_poses):
    cam_to_world = np.eye(4)
    xyzs = [cam_to_world[:3, 3]]
    for p in local_poses:
        cam_to_world = cam_to_world @ p
        xyzs.append(cam_to_world[:3, 3])
    return np.array(xyzs)


def snippet_relative(gt, pred, track_length=5):
    ates = []
    for i in range(len(gt) - 1):
        g = (np.linalg.inv(gt[i]) @ gt[i:i + track_length])[:, :3, 3]
        p = (np.linalg.inv(pred[i]) @ pred[i:i + track_length])[:, :3, 3]
        ates.append(compute_ate(g, p))
    return {"mean": float(np.mean(ates)), "std": float(np.std(ates)), "num_snippets": len(ates)}


def snippet_chained(gt, pred, track_length=5):
    def locals_of(poses):
        return [np.linalg.inv(np.linalg.inv(poses[i - 1]) @ poses[i]) for i in range(1, len(poses))]

    gl, pl = locals_of(gt), locals_of(pred)
    ates = []
    for i in range(len(gt) - 1):
        ates.append(compute_ate(dump_xyz(gl[i:i + track_length - 1]),
                                dump_xyz(pl[i:i + track_length - 1])))
    return {"mean": float(np.mean(ates)), "std": float(np.std(ates)), "num_snippets": len(ates)}


def main():
    gt_path, pred_path, align = sys.argv[1], sys.argv[2], sys.argv[3]
    gt_raw, pred_raw = load_poses(gt_path), load_poses(pred_path)
    assert gt_raw.shape == pred_raw.shape, "trajectory lengths differ"

    gt = np.linalg.inv(gt_raw[0]) @ gt_raw
    pred = np.linalg.inv(pred_raw[0]) @ pred_raw

    traj_ref = PosePath3D(poses_se3=[p.copy() for p in gt])
    traj_est = PosePath3D(poses_se3=[p.copy() for p in pred])
    out = {"align": align}
    if align == "none":
        scale, rot, trans = 1.0, np.eye(3), np.zeros(3)
    elif align == "scale":
        x, y = traj_est.positions_xyz, traj_ref.positions_xyz
        scale = float(np.sum(x * y) / np.sum(x ** 2))
        rot, trans = np.eye(3), np.zeros(3)
        traj_est.scale(scale)
    elif align in ("6dof", "7dof"):
        with_scale = align == "7dof"
        r0, t0, s0 = geometry.umeyama_alignment(traj_est.positions_xyz.T,
                                                traj_ref.positions_xyz.T, with_scale)
        rot, trans, scale = traj_est.align(traj_ref, correct_scale=with_scale)
        assert np.allclose(r0, rot) and np.allclose(t0, trans) and np.isclose(s0, scale)
        scale = float(scale)
    else:
        raise SystemExit("unknown alignment " + align)
    out["scale"] = scale
    out["rotation"] = np.asarray(rot).tolist()
    out["translation"] = np.asarray(trans).tolist()

    aligned = np.array(traj_est.poses_se3)

    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    out["ate_m"] = float(ape.get_statistic(metrics.StatisticsType.rmse))
    for key, rel in (("rpe_trans_m", metrics.PoseRelation.translation_part),
                     ("rpe_rot_deg", metrics.PoseRelation.rotation_angle_deg)):
        rpe = metrics.RPE(rel, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((traj_ref, traj_est))
        out[key] = float(rpe.get_statistic(metrics.StatisticsType.mean))

    # kitti-odom-eval's compute_RPE angle: the devkit's acos of the trace, which differs
    # from evo's so3_log angle where the rotations are not exactly orthonormal (raw KITTI).
    rot = []
    for i in range(len(gt) - 1):
        e = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[i + 1]) @ (np.linalg.inv(aligned[i]) @ aligned[i + 1])
        rot.append(rotation_error(e))
    out["rpe_rot_deg_devkit"] = float(np.mean(rot) * 180.0 / np.pi)

    errs = calc_sequence_errors(gt, aligned)
    out["num_segments"] = len(errs)
    if errs:
        out["e_t_percent"] = float(np.mean([e[2] for e in errs]) * 100.0)
        out["e_r_deg_per_100m"] = float(np.mean([e[1] for e in errs]) / np.pi * 180.0 * 100.0)
    else:
        out["e_t_percent"] = None
        out["e_r_deg_per_100m"] = None
    per_length = []
    for length in LENGTHS:
        these = [e for e in errs if e[3] == length]
        per_length.append({
            "length_m": length,
            "num_segments": len(these),
            "e_t_percent": float(np.mean([e[2] for e in these]) * 100.0) if these else None,
            "e_r_deg_per_100m": float(np.mean([e[1] for e in these]) / np.pi * 18000.0) if these else None,
        })
    out["per_length"] = per_length
    out["snippet_ate"] = snippet_relative(gt_raw, pred_raw)
    out["snippet_ate_chained"] = snippet_chained(gt_raw, pred_raw)
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
