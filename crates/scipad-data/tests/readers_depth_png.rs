//! Improved ground-truth depth PNGs: uint16, depth = value / 256, 0 = invalid.

use scipad_data::depth_png::{
    decode_depth_png, depth_to_u16, encode_depth_png, read_depth_png, write_depth_png,
};
use scipad_data::velodyne::DepthMap;
use scipad_data::DataError;

#[test]
fn round_trip_is_exact_for_multiples_of_1_256() {
    let (w, h) = (7, 3);
    let data: Vec<f32> = (0..w * h)
        .map(|i| {
            if i % 4 == 0 {
                0.0
            } else {
                i as f32 * 3.25 + 1.0 / 256.0
            }
        })
        .collect();
    let map = DepthMap {
        width: w,
        height: h,
        data,
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("0000000005.png");
    write_depth_png(&path, &map).unwrap();
    let back = read_depth_png(&path).unwrap();
    assert_eq!(back, map);
    assert_eq!(back.valid_count(), w * h - 6);
}

#[test]
fn encoding_rounds_and_saturates_like_kittis_devkit() {
    assert_eq!(depth_to_u16(0.0), 0);
    assert_eq!(depth_to_u16(-1.0), 0);
    assert_eq!(depth_to_u16(f32::NAN), 0);
    assert_eq!(depth_to_u16(1.0), 256);
    // 10.001953125 * 256 = 2560.5 -> 2561 (half away from zero, as MATLAB's uint16()).
    assert_eq!(depth_to_u16(10.001953125), 2561);
    assert_eq!(depth_to_u16(1000.0), 65535);
    // The PNG really is 16-bit big-endian greyscale: decode it with the png crate directly.
    let map = DepthMap {
        width: 2,
        height: 1,
        data: vec![1.0, 255.99609375],
    };
    let bytes = encode_depth_png(&map).unwrap();
    let mut reader = png::Decoder::new(std::io::Cursor::new(&bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0u8; reader.output_buffer_size().unwrap()];
    reader.next_frame(&mut buf).unwrap();
    assert_eq!(&buf[..4], &[0x01, 0x00, 0xff, 0xff]);
}

#[test]
fn an_eight_bit_png_is_rejected_with_the_file_name() {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, 2, 2);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&[1, 2, 3, 4]).unwrap();
    }
    let err = decode_depth_png("gt/0000000001.png", &bytes).unwrap_err();
    assert!(matches!(err, DataError::Image { .. }), "{err:?}");
    assert!(
        err.to_string().contains("gt/0000000001.png") && err.to_string().contains("16-bit"),
        "{err}"
    );
    let err = decode_depth_png("gt/0000000002.png", &bytes[..bytes.len() / 2]).unwrap_err();
    assert!(err.to_string().contains("gt/0000000002.png"), "{err}");
}
