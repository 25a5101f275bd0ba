//! Calibration readers: the real KITTI text format, and errors that name file, key and line.

use scipad_data::calib::{CalibFile, CamToCam, OdometryCalib, VeloToCam};
use scipad_data::DataError;

mod readers_common;
use readers_common::{CAM_TO_CAM, VELO_TO_CAM};

#[test]
fn reads_real_cam_to_cam_format() {
    let c = CamToCam::parse("calib_cam_to_cam.txt", CAM_TO_CAM).unwrap();
    assert_eq!(c.cameras[2].p_rect[0], [721.5377, 0.0, 609.5593, 44.85728]);
    assert_eq!(c.cameras[2].p_rect[2][3], 2.745884e-03);
    assert_eq!(c.cameras[2].s_rect, [1242.0, 375.0]);
    assert_eq!(c.r_rect_00[1][2], -4.278459e-03);
    assert!(c.cameras[0].k.is_some());
    assert!(c.cameras[2].k.is_none());
    let k = c.cameras[2].normalised_intrinsics();
    assert_eq!(k.fx, 721.5377 / 1242.0);
    assert_eq!(k.cy, 172.854 / 375.0);
    // Written back in KITTI's format, it reads back identically (exact f64 round trip).
    let again = CamToCam::parse("again.txt", &c.to_kitti_text()).unwrap();
    assert_eq!(again, c);
}

#[test]
fn reads_velo_to_cam() {
    let v = VeloToCam::parse("calib_velo_to_cam.txt", VELO_TO_CAM).unwrap();
    assert_eq!(v.r[2][0], 9.998621e-01);
    assert_eq!(v.t, [-4.069766e-03, -7.631618e-02, -2.717806e-01]);
    let m = v.to_mat4();
    assert_eq!(m[1][3], -7.631618e-02);
    assert_eq!(m[3], [0.0, 0.0, 0.0, 1.0]);
    assert_eq!(VeloToCam::parse("x", &v.to_kitti_text()).unwrap(), v);
    // The non-numeric value is kept as text.
    let f = CalibFile::parse("calib_velo_to_cam.txt", VELO_TO_CAM).unwrap();
    assert_eq!(f.text("calib_time").unwrap(), "15-Mar-2012 11:37:16");
}

#[test]
fn missing_calibration_key_names_file_and_key() {
    let text: String = CAM_TO_CAM
        .lines()
        .filter(|l| !l.starts_with("P_rect_02"))
        .map(|l| format!("{l}\n"))
        .collect();
    let err = CamToCam::parse("/data/2011_09_26/calib_cam_to_cam.txt", &text).unwrap_err();
    match &err {
        DataError::MissingKey { path, key } => {
            assert_eq!(
                path.to_str().unwrap(),
                "/data/2011_09_26/calib_cam_to_cam.txt"
            );
            assert_eq!(key, "P_rect_02");
        }
        other => panic!("expected MissingKey, got {other:?}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains("calib_cam_to_cam.txt") && msg.contains("P_rect_02"),
        "{msg}"
    );
}

#[test]
fn bad_number_and_wrong_count_give_the_line() {
    let text = VELO_TO_CAM.replace("T: -4.069766e-03", "T: -4.0697x6e-03");
    let err = VeloToCam::parse("calib_velo_to_cam.txt", &text).unwrap_err();
    assert!(matches!(err, DataError::Parse { line: 3, .. }), "{err:?}");
    assert!(
        err.to_string().starts_with("calib_velo_to_cam.txt:3:"),
        "{err}"
    );

    let text = VELO_TO_CAM.replace("T: -4.069766e-03 ", "T: ");
    let err = VeloToCam::parse("calib_velo_to_cam.txt", &text).unwrap_err();
    assert!(
        err.to_string().contains("expected 3 numbers, found 2"),
        "{err}"
    );

    let err = CalibFile::parse("c.txt", "P0: 1 2 3\nthis line has no colon\n").unwrap_err();
    assert!(matches!(err, DataError::Parse { line: 2, .. }), "{err:?}");
}

#[test]
fn odometry_calib_reads_p0_to_p3_and_tr() {
    let text = "P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
";
    let c = OdometryCalib::parse("sequences/09/calib.txt", text).unwrap();
    assert_eq!(c.p[2][0][3], 45.38225);
    assert_eq!(c.tr.unwrap()[2][3], -2.921968648686e-01);
    assert_eq!(OdometryCalib::parse("x", &c.to_kitti_text()).unwrap(), c);
    let without_p3: String = text
        .lines()
        .filter(|l| !l.starts_with("P3"))
        .map(|l| format!("{l}\n"))
        .collect();
    let err = OdometryCalib::parse("sequences/09/calib.txt", &without_p3).unwrap_err();
    assert!(
        matches!(&err, DataError::MissingKey { key, .. } if key == "P3"),
        "{err:?}"
    );
}
