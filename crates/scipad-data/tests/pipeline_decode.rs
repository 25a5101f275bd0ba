//! PNG / JPEG decoding: colour conversions to RGB, and clear errors naming the file for
//! truncated, corrupt and unknown data.

use std::path::Path;

use scipad_data::decode::{decode_file, decode_rgb8, sniff_format, ImageFormat, Rgb8Image};
use scipad_data::DataError;

fn encode_png(w: u32, h: u32, color: png::ColorType, depth: png::BitDepth, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(color);
        enc.set_depth(depth);
        let mut writer = enc.write_header().unwrap();
        writer.write_image_data(data).unwrap();
    }
    out
}

fn encode_jpeg(w: u32, h: u32, color: image::ExtendedColorType, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95)
        .encode(data, w, h, color)
        .unwrap();
    out
}

/// A smooth gradient (JPEG at quality 95 reproduces it within a few levels).
fn gradient(w: u32, h: u32) -> Vec<u8> {
    let mut d = Vec::new();
    for y in 0..h {
        for x in 0..w {
            d.extend_from_slice(&[(x * 255 / w) as u8, (y * 255 / h) as u8, 128]);
        }
    }
    d
}

fn assert_image_error(err: DataError, name: &str) {
    match &err {
        DataError::Image { path, message } => {
            assert_eq!(path, Path::new(name));
            assert!(!message.is_empty());
        }
        other => panic!("expected DataError::Image, got {other:?}"),
    }
    assert!(
        err.to_string().contains(name),
        "message must name the file: {err}"
    );
}

#[test]
fn png_rgb_grey_rgba_and_16_bit_become_rgb8() {
    let (w, h) = (5u32, 3u32);
    let rgb = gradient(w, h);
    let img = decode_rgb8(
        &encode_png(w, h, png::ColorType::Rgb, png::BitDepth::Eight, &rgb),
        Path::new("a.png"),
    )
    .unwrap();
    assert_eq!((img.width, img.height), (w, h));
    assert_eq!(img.data, rgb);

    let grey: Vec<u8> = (0..w * h).map(|i| (i * 17) as u8).collect();
    let g = decode_rgb8(
        &encode_png(w, h, png::ColorType::Grayscale, png::BitDepth::Eight, &grey),
        Path::new("g.png"),
    )
    .unwrap();
    for (i, px) in g.data.chunks_exact(3).enumerate() {
        assert_eq!(px, [grey[i]; 3]);
    }

    // RGBA: alpha dropped, colour kept (Pillow's RGBA -> RGB).
    let rgba: Vec<u8> = rgb
        .chunks_exact(3)
        .flat_map(|p| [p[0], p[1], p[2], 7])
        .collect();
    let a = decode_rgb8(
        &encode_png(w, h, png::ColorType::Rgba, png::BitDepth::Eight, &rgba),
        Path::new("a.png"),
    )
    .unwrap();
    assert_eq!(a.data, rgb);

    // Grey + alpha.
    let la: Vec<u8> = grey.iter().flat_map(|&v| [v, 200]).collect();
    let l = decode_rgb8(
        &encode_png(
            w,
            h,
            png::ColorType::GrayscaleAlpha,
            png::BitDepth::Eight,
            &la,
        ),
        Path::new("la.png"),
    )
    .unwrap();
    assert_eq!(l, g);

    // 16-bit RGB: the high byte survives.
    let rgb16: Vec<u8> = rgb.iter().flat_map(|&v| [v, 0x5A]).collect();
    let s = decode_rgb8(
        &encode_png(w, h, png::ColorType::Rgb, png::BitDepth::Sixteen, &rgb16),
        Path::new("s.png"),
    )
    .unwrap();
    assert_eq!(s.data, rgb);
}

#[test]
fn jpeg_rgb_and_grey_become_rgb8() {
    let (w, h) = (48u32, 16u32);
    let rgb = gradient(w, h);
    let bytes = encode_jpeg(w, h, image::ExtendedColorType::Rgb8, &rgb);
    assert_eq!(sniff_format(&bytes), Some(ImageFormat::Jpeg));
    let img = decode_rgb8(&bytes, Path::new("f.jpg")).unwrap();
    assert_eq!((img.width, img.height), (w, h));
    let max = img
        .data
        .iter()
        .zip(&rgb)
        .map(|(a, b)| a.abs_diff(*b))
        .max()
        .unwrap();
    assert!(
        max <= 12,
        "JPEG q95 of a gradient should be close, max diff {max}"
    );

    let grey: Vec<u8> = (0..w * h).map(|i| ((i % w) * 5) as u8).collect();
    let g = decode_rgb8(
        &encode_jpeg(w, h, image::ExtendedColorType::L8, &grey),
        Path::new("g.jpg"),
    )
    .unwrap();
    assert_eq!(g.data.len(), (w * h * 3) as usize);
    assert!(
        g.data.chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]),
        "grey JPEG -> R = G = B"
    );
}

#[test]
fn format_is_sniffed_not_taken_from_the_extension() {
    let (w, h) = (4u32, 4u32);
    let png_bytes = encode_png(
        w,
        h,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &gradient(w, h),
    );
    assert_eq!(sniff_format(&png_bytes), Some(ImageFormat::Png));
    // A PNG named .jpg decodes as a PNG.
    assert!(decode_rgb8(&png_bytes, Path::new("really_a_png.jpg")).is_ok());
}

#[test]
fn truncated_png_is_an_error_naming_the_file() {
    let (w, h) = (64u32, 32u32);
    let bytes = encode_png(
        w,
        h,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &gradient(w, h),
    );
    for cut in [bytes.len() / 2, bytes.len() - 13, 20] {
        let err = decode_rgb8(&bytes[..cut], Path::new("seq/0000000005.png")).unwrap_err();
        assert_image_error(err, "seq/0000000005.png");
    }
}

#[test]
fn truncated_jpeg_is_an_error_naming_the_file() {
    let (w, h) = (64u32, 48u32);
    let bytes = encode_jpeg(w, h, image::ExtendedColorType::Rgb8, &gradient(w, h));
    for cut in [bytes.len() / 2, bytes.len() - 2, 100] {
        let err = decode_rgb8(&bytes[..cut], Path::new("seq/0000000007.jpg")).unwrap_err();
        assert_image_error(err, "seq/0000000007.jpg");
    }
}

#[test]
fn garbage_and_corrupt_data_are_errors_naming_the_file() {
    let err = decode_rgb8(b"this is not an image at all", Path::new("notes.png")).unwrap_err();
    assert_image_error(err, "notes.png");
    let err = decode_rgb8(&[], Path::new("empty.jpg")).unwrap_err();
    assert_image_error(err, "empty.jpg");

    // A PNG with a damaged IDAT payload (CRC and zlib both fail).
    let (w, h) = (16u32, 16u32);
    let mut bytes = encode_png(
        w,
        h,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &gradient(w, h),
    );
    let n = bytes.len();
    for b in &mut bytes[60..n - 20] {
        *b ^= 0xA5;
    }
    let err = decode_rgb8(&bytes, Path::new("bad.png")).unwrap_err();
    assert_image_error(err, "bad.png");

    // A JPEG whose header survives but whose markers are garbage.
    let mut jpg = encode_jpeg(w, h, image::ExtendedColorType::Rgb8, &gradient(w, h));
    let m = jpg.len();
    for b in &mut jpg[4..m] {
        *b = 0xFF;
    }
    let err = decode_rgb8(&jpg, Path::new("bad.jpg")).unwrap_err();
    assert_image_error(err, "bad.jpg");
}

#[test]
fn missing_file_is_an_io_error_naming_it() {
    let err = decode_file(Path::new("/nonexistent/dir/0000000000.png")).unwrap_err();
    assert!(matches!(err, DataError::Io { .. }));
    assert!(err.to_string().contains("/nonexistent/dir/0000000000.png"));
}

#[test]
fn real_photo_decodes() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/images/monodepth2_test_image.jpg");
    if !path.exists() {
        eprintln!(
            "skipping: {} not found (shared reference data absent)",
            path.display()
        );
        return;
    }
    let img: Rgb8Image = decode_file(&path).unwrap();
    assert_eq!((img.width, img.height), (638, 235));
    // A street photo is not flat: its channels vary.
    let (min, max) = img
        .data
        .iter()
        .fold((255u8, 0u8), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(max - min > 100);
}

#[test]
fn flip_mirrors_columns() {
    let img = Rgb8Image::from_raw(3, 2, (0..18).collect()).unwrap();
    let f = img.flipped_horizontally();
    for y in 0..2 {
        for x in 0..3 {
            assert_eq!(f.pixel(x, y), img.pixel(2 - x, y));
        }
    }
    assert_eq!(f.flipped_horizontally(), img);
}

/// A PNG whose valid IHDR claims `w` x `h` RGB8 pixels, followed by a small IDAT and IEND.
fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    let mut out = vec![0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
    let mut chunk = |kind: &[u8], data: &[u8]| {
        out.extend((data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend(data);
        out.extend(&body);
        out.extend(crc32fast::hash(&body).to_be_bytes());
    };
    let mut ihdr = Vec::new();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    chunk(b"IHDR", &ihdr);
    chunk(b"IDAT", &[0x78, 0x01, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
    chunk(b"IEND", &[]);
    out
}

/// A header claiming more pixels than a frame may take is refused before any pixel buffer is
/// allocated: a PNG claiming 160 x 150,994,944 pixels (72 GB; the shape fuzzing found, whose
/// 10 KB file is in fuzz/corpus/image/), and a JPEG whose frame header is patched to
/// 16000 x 16000.
#[test]
fn a_header_claiming_a_huge_image_is_refused_before_allocating() {
    let png = png_claiming(160, 150_994_944);
    let err = decode_rgb8(&png, Path::new("image_02/data/0000000000.png")).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("160x150994944") && msg.contains("256 MiB"),
        "{msg}"
    );
    assert_image_error(err, "image_02/data/0000000000.png");

    let (w, h) = (16u32, 8u32);
    let mut jpeg = encode_jpeg(w, h, image::ExtendedColorType::Rgb8, &gradient(w, h));
    let sof = jpeg
        .windows(2)
        .position(|m| m[0] == 0xFF && m[1] == 0xC0)
        .expect("a baseline frame header");
    // FF C0, length (2), precision (1), height (2), width (2).
    // 16000 x 16000: inside zune-jpeg's own 16384 limit, 732 MiB decoded.
    jpeg[sof + 5..sof + 9].copy_from_slice(&[0x3E, 0x80, 0x3E, 0x80]);
    let err = decode_rgb8(&jpeg, Path::new("frame.jpg")).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("16000x16000"), "{msg}");
    assert_image_error(err, "frame.jpg");
}
