//! NumPy `.npy` / `.npz` files: what Monodepth2's scripts read and write.
//!
//! - `disp.npy`: `np.save(path, pred_disps)`, a regular `(N, h, w)` `float32` array
//!   ([`read_npy`], [`write_npy`]; `<f8` is read and narrowed to `f32`).
//! - `gt_depths.npz`: `export_gt_depth.py` does `np.savez_compressed(path,
//!   data=np.array(gt_depths))`. The KITTI maps have different sizes, so `data.npy` holds an
//!   *object* array (`descr '|O'`) whose payload is a pickle: `numpy._core.multiarray.
//!   _reconstruct(ndarray, (0,), b'b')` + `__setstate__((1, shape, dtype, fortran, raw))` for
//!   the outer array, with a list of per-image `float32` arrays pickled the same way.
//!   [`read_gt_depths_npz`] runs a small pickle machine over the opcodes NumPy and Python 2
//!   emit (protocols 2–5: `GLOBAL`/`STACK_GLOBAL`, `REDUCE`, `BUILD`, memo, framing,
//!   `_codecs.encode` for Python-2 byte strings); [`write_gt_depths_npz`] writes protocol 3
//!   with `numpy.core.multiarray._reconstruct`, which NumPy 1.x and 2.x both load with
//!   `np.load(path, allow_pickle=True)`. If all maps share one size NumPy stores a regular
//!   `(N, h, w)` array instead; both forms are read.

use std::cell::RefCell;
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::rc::Rc;

use crate::depth::DepthImage;

/// A file that could not be read or written, with the file and the reason.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {what}")]
    Malformed { path: PathBuf, what: String },
}

fn malformed(path: &Path, what: impl Into<String>) -> NpyError {
    NpyError::Malformed {
        path: path.to_path_buf(),
        what: what.into(),
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> NpyError + '_ {
    move |source| NpyError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A dense `f32` array in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArrayF32 {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl NdArrayF32 {
    /// `(N, h, w)` split into N images. Errors unless the array has three dimensions.
    pub fn into_images(self) -> Result<Vec<DepthImage>, String> {
        let &[n, h, w] = self.shape.as_slice() else {
            return Err(format!(
                "expected a (N, h, w) array, found shape {:?}",
                self.shape
            ));
        };
        if n == 0 {
            return Ok(Vec::new());
        }
        Ok(self
            .data
            .chunks_exact(h * w)
            .map(|c| DepthImage::new(h, w, c.to_vec()))
            .collect())
    }
}

/// The parsed `.npy` header.
#[derive(Debug, Clone, PartialEq)]
struct Header {
    descr: String,
    fortran: bool,
    shape: Vec<usize>,
}

fn parse_header(text: &str) -> Result<Header, String> {
    let field = |key: &str| -> Result<&str, String> {
        let k = format!("'{key}'");
        let at = text
            .find(&k)
            .ok_or_else(|| format!("header has no {k}: {text:?}"))?;
        let rest = text[at + k.len()..].trim_start();
        rest.strip_prefix(':')
            .map(str::trim_start)
            .ok_or_else(|| format!("header: no ':' after {k}"))
    };
    let d = field("descr")?;
    let q = d.chars().next().filter(|c| *c == '\'' || *c == '"');
    let q = q.ok_or_else(|| format!("header: descr is not a string: {d:?}"))?;
    let end = d[1..]
        .find(q)
        .ok_or_else(|| "header: unterminated descr".to_string())?;
    let descr = d[1..1 + end].to_string();
    let f = field("fortran_order")?;
    let fortran = if f.starts_with("True") {
        true
    } else if f.starts_with("False") {
        false
    } else {
        return Err(format!(
            "header: fortran_order is neither True nor False: {f:?}"
        ));
    };
    let s = field("shape")?;
    let s = s
        .strip_prefix('(')
        .ok_or_else(|| format!("header: shape is not a tuple: {s:?}"))?;
    let close = s
        .find(')')
        .ok_or_else(|| "header: unterminated shape".to_string())?;
    let shape = s[..close]
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.trim_end_matches('L')
                .parse::<usize>()
                .map_err(|_| format!("header: bad dimension {t:?}"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Header {
        descr,
        fortran,
        shape,
    })
}

fn read_header(r: &mut impl Read) -> Result<Header, String> {
    let mut magic = [0u8; 8];
    r.read_exact(&mut magic)
        .map_err(|e| format!("too short for a .npy header ({e})"))?;
    if &magic[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (no \\x93NUMPY magic)".into());
    }
    let len = match magic[6] {
        1 => {
            let mut b = [0u8; 2];
            r.read_exact(&mut b).map_err(|e| e.to_string())?;
            u16::from_le_bytes(b) as usize
        }
        2 | 3 => {
            let mut b = [0u8; 4];
            r.read_exact(&mut b).map_err(|e| e.to_string())?;
            u32::from_le_bytes(b) as usize
        }
        v => return Err(format!("unsupported .npy format version {v}")),
    };
    let h = read_up_to(r, len).map_err(|e| format!("truncated .npy header ({e})"))?;
    parse_header(&String::from_utf8_lossy(&h))
}

/// Exactly `n` bytes of `r`. The buffer grows with the bytes that arrive, so a length field
/// that lies (4 GB promised by a 100-byte file) costs nothing (found by fuzzing).
fn read_up_to(r: &mut impl Read, n: usize) -> std::io::Result<Vec<u8>> {
    let mut b = Vec::with_capacity(n.min(1 << 16));
    r.take(n as u64).read_to_end(&mut b)?;
    if b.len() < n {
        return Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            format!("{} of {n} bytes", b.len()),
        ));
    }
    Ok(b)
}

/// Element type of a numeric descr.
#[derive(Debug, Clone, Copy)]
enum Num {
    F4,
    F8,
}

fn numeric(descr: &str) -> Result<(Num, bool), String> {
    // Not `split_at`: a first character of several bytes would panic (found by fuzzing).
    let (endian, kind) = descr.split_at_checked(1).unwrap_or(("", descr));
    let big = match endian {
        "<" | "|" | "=" => false,
        ">" => true,
        _ => return Err(format!("unsupported dtype {descr:?}")),
    };
    match kind {
        "f4" => Ok((Num::F4, big)),
        "f8" => Ok((Num::F8, big)),
        _ => Err(format!(
            "unsupported dtype {descr:?} (expected float32 '<f4' or float64 '<f8')"
        )),
    }
}

fn decode_floats(raw: &[u8], num: Num, big: bool) -> Vec<f32> {
    match num {
        Num::F4 => raw
            .chunks_exact(4)
            .map(|c| {
                let b = [c[0], c[1], c[2], c[3]];
                if big {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            })
            .collect(),
        Num::F8 => raw
            .chunks_exact(8)
            .map(|c| {
                let b: [u8; 8] = c.try_into().unwrap();
                (if big {
                    f64::from_be_bytes(b)
                } else {
                    f64::from_le_bytes(b)
                }) as f32
            })
            .collect(),
    }
}

fn fortran_to_c(shape: &[usize], data: Vec<f32>) -> Vec<f32> {
    if shape.len() < 2 {
        return data;
    }
    // Fortran index = i0 + d0*(i1 + d1*(i2 ...)); walk C order and gather.
    let n = data.len();
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..n {
        let mut f = 0usize;
        for k in (0..shape.len()).rev() {
            f = f * shape[k] + idx[k];
        }
        out.push(data[f]);
        for k in (0..shape.len()).rev() {
            idx[k] += 1;
            if idx[k] < shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    out
}

fn read_numeric_body(r: &mut impl Read, h: &Header, path: &Path) -> Result<NdArrayF32, NpyError> {
    let (num, big) = numeric(&h.descr).map_err(|e| malformed(path, e))?;
    let size = match num {
        Num::F4 => 4,
        Num::F8 => 8,
    };
    let count = h
        .shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .filter(|c| c.checked_mul(size).is_some())
        .ok_or_else(|| malformed(path, format!("shape {:?} overflows", h.shape)))?;
    let mut raw = Vec::new();
    r.read_to_end(&mut raw).map_err(io_err(path))?;
    if raw.len() < count * size {
        return Err(malformed(
            path,
            format!(
                "truncated data: shape {:?} needs {} bytes, found {}",
                h.shape,
                count * size,
                raw.len()
            ),
        ));
    }
    let mut data = decode_floats(&raw[..count * size], num, big);
    if h.fortran {
        data = fortran_to_c(&h.shape, data);
    }
    Ok(NdArrayF32 {
        shape: h.shape.clone(),
        data,
    })
}

/// Read a float `.npy` (`<f4`, or `<f8` narrowed to `f32`).
pub fn read_npy(path: impl AsRef<Path>) -> Result<NdArrayF32, NpyError> {
    let path = path.as_ref();
    let mut r = BufReader::new(File::open(path).map_err(io_err(path))?);
    let h = read_header(&mut r).map_err(|e| malformed(path, e))?;
    read_numeric_body(&mut r, &h, path)
}

/// Read a `(N, h, w)` float `.npy` as N images (`--pred disp.npy`).
pub fn read_npy_images(path: impl AsRef<Path>) -> Result<Vec<DepthImage>, NpyError> {
    let path = path.as_ref();
    read_npy(path)?
        .into_images()
        .map_err(|e| malformed(path, e))
}

fn header_bytes(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims = match shape {
        [d] => format!("({d},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut text = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    // magic (6) + version (2) + length (2) + text + '\n' is a multiple of 64.
    let total = 10 + text.len() + 1;
    text.push_str(&" ".repeat((64 - total % 64) % 64));
    text.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(text.len() as u16).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out
}

fn write_f32_npy(w: &mut impl Write, shape: &[usize], data: &[f32]) -> std::io::Result<()> {
    assert_eq!(
        shape.iter().product::<usize>(),
        data.len(),
        "shape and data"
    );
    w.write_all(&header_bytes("<f4", shape))?;
    for v in data {
        w.write_all(&v.to_le_bytes())?;
    }
    Ok(())
}

/// Write a `float32` `.npy` (what `np.save` writes for a C-contiguous `float32` array).
pub fn write_npy(path: impl AsRef<Path>, shape: &[usize], data: &[f32]) -> Result<(), NpyError> {
    let path = path.as_ref();
    let mut w = BufWriter::new(File::create(path).map_err(io_err(path))?);
    write_f32_npy(&mut w, shape, data)
        .and_then(|_| w.flush())
        .map_err(io_err(path))
}

/// Write N same-sized images as one `(N, h, w)` `float32` `.npy`.
pub fn write_npy_images(path: impl AsRef<Path>, images: &[DepthImage]) -> Result<(), NpyError> {
    let path = path.as_ref();
    let (h, w) = images.first().map_or((0, 0), |i| (i.height, i.width));
    if let Some(i) = images.iter().position(|im| (im.height, im.width) != (h, w)) {
        return Err(malformed(
            path,
            format!("image {i} is not {h}x{w}: a .npy array needs one size"),
        ));
    }
    let data: Vec<f32> = images.iter().flat_map(|i| i.data.iter().copied()).collect();
    write_npy(path, &[images.len(), h, w], &data)
}

// ---------------------------------------------------------------------------------------
// .npz

fn open_member(path: &Path, name: &str) -> Result<zip::ZipArchive<BufReader<File>>, NpyError> {
    let f = File::open(path).map_err(io_err(path))?;
    let z = zip::ZipArchive::new(BufReader::new(f))
        .map_err(|e| malformed(path, format!("not a zip (.npz) archive: {e}")))?;
    if z.index_for_name(name).is_none() {
        let names: Vec<String> = z
            .file_names()
            .filter_map(|n| n.ok().map(|n| n.to_string()))
            .collect();
        return Err(malformed(
            path,
            format!("no array {name:?} in the archive (members: {names:?})"),
        ));
    }
    Ok(z)
}

/// Read the regular float array `name` (e.g. `"data"`) of an `.npz`.
pub fn read_npz_array(path: impl AsRef<Path>, name: &str) -> Result<NdArrayF32, NpyError> {
    let path = path.as_ref();
    let member = format!("{name}.npy");
    let mut z = open_member(path, &member)?;
    let mut f = z
        .by_name(&member)
        .map_err(|e| malformed(path, format!("{member}: {e}")))?;
    let h = read_header(&mut f).map_err(|e| malformed(path, format!("{member}: {e}")))?;
    if h.descr.ends_with('O') {
        return Err(malformed(
            path,
            format!("{member} is an object array; use read_gt_depths_npz"),
        ));
    }
    read_numeric_body(&mut f, &h, path)
}

/// Read Monodepth2's `gt_depths.npz` (`data`: an object array of 2-D float maps, or a
/// regular `(N, h, w)` array when all maps share a size).
pub fn read_gt_depths_npz(path: impl AsRef<Path>) -> Result<Vec<DepthImage>, NpyError> {
    let path = path.as_ref();
    let member = "data.npy";
    let mut z = open_member(path, member)?;
    let f = z
        .by_name(member)
        .map_err(|e| malformed(path, format!("{member}: {e}")))?;
    let mut f = BufReader::with_capacity(1 << 20, f);
    let h = read_header(&mut f).map_err(|e| malformed(path, format!("{member}: {e}")))?;
    if !h.descr.ends_with('O') {
        let a = read_numeric_body(&mut f, &h, path)?;
        return match a.shape.len() {
            2 => Ok(vec![DepthImage::new(a.shape[0], a.shape[1], a.data)]),
            _ => a.into_images().map_err(|e| malformed(path, e)),
        };
    }
    let value = pickle::load(&mut f).map_err(|e| malformed(path, format!("{member}: {e}")))?;
    pickle::object_array_to_images(value).map_err(|e| malformed(path, format!("{member}: {e}")))
}

fn zip_options() -> zip::write::SimpleFileOptions {
    zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .large_file(true)
}

/// Write one regular `float32` array as `name` in a compressed `.npz`
/// (`np.savez_compressed(path, name=array)`).
pub fn write_npz_array(
    path: impl AsRef<Path>,
    name: &str,
    shape: &[usize],
    data: &[f32],
) -> Result<(), NpyError> {
    let path = path.as_ref();
    let f = File::create(path).map_err(io_err(path))?;
    let mut z = zip::ZipWriter::new(BufWriter::new(f));
    let zerr = |e: zip::result::ZipError| malformed(path, format!("writing the archive: {e}"));
    z.start_file(format!("{name}.npy"), zip_options())
        .map_err(zerr)?;
    write_f32_npy(&mut z, shape, data).map_err(io_err(path))?;
    z.finish().map_err(zerr)?.flush().map_err(io_err(path))
}

/// Write `gt_depths.npz` as `export_gt_depth.py` does: `data` is an object array of the
/// (differently sized) `float32` maps, pickled; `np.load(path, allow_pickle=True)["data"]`
/// reads it back.
pub fn write_gt_depths_npz(path: impl AsRef<Path>, maps: &[DepthImage]) -> Result<(), NpyError> {
    let path = path.as_ref();
    let f = File::create(path).map_err(io_err(path))?;
    let mut z = zip::ZipWriter::new(BufWriter::new(f));
    let zerr = |e: zip::result::ZipError| malformed(path, format!("writing the archive: {e}"));
    z.start_file("data.npy", zip_options()).map_err(zerr)?;
    z.write_all(&header_bytes("|O", &[maps.len()]))
        .map_err(io_err(path))?;
    pickle::dump_object_array(&mut z, maps).map_err(io_err(path))?;
    z.finish().map_err(zerr)?.flush().map_err(io_err(path))
}

// ---------------------------------------------------------------------------------------
// pickle

mod pickle {
    use super::*;

    /// What the machine builds: enough of Python's object model for NumPy arrays.
    #[derive(Debug, Clone)]
    #[allow(dead_code)] // payloads kept for error messages and future opcodes
    pub enum Value {
        None,
        Bool(bool),
        Int(i64),
        Float(f64),
        Str(Rc<str>),
        Bytes(Rc<Vec<u8>>),
        Tuple(Rc<Vec<Value>>),
        List(Rc<RefCell<Vec<Value>>>),
        Dict(Rc<RefCell<Vec<(Value, Value)>>>),
        Global(Rc<str>, Rc<str>),
        Dtype(Rc<RefCell<Dtype>>),
        Array(Rc<RefCell<Array>>),
        Mark,
    }

    #[derive(Debug, Clone)]
    pub struct Dtype {
        pub kind: String,
        pub big_endian: bool,
    }

    #[derive(Debug, Clone, Default)]
    pub struct Array {
        pub shape: Vec<usize>,
        pub dtype: Option<Rc<RefCell<Dtype>>>,
        pub fortran: bool,
        pub raw: Option<Rc<Vec<u8>>>,
        pub objects: Option<Vec<Value>>,
    }

    fn kind_name(v: &Value) -> &'static str {
        match v {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::Tuple(_) => "tuple",
            Value::List(_) => "list",
            Value::Dict(_) => "dict",
            Value::Global(..) => "global",
            Value::Dtype(_) => "dtype",
            Value::Array(_) => "ndarray",
            Value::Mark => "mark",
        }
    }

    struct Machine<'r, R: Read> {
        r: &'r mut R,
        stack: Vec<Value>,
        memo: HashMap<u32, Value>,
        pos: u64,
    }

    type Res<T> = Result<T, String>;

    impl<R: Read> Machine<'_, R> {
        fn bytes(&mut self, n: usize) -> Res<Vec<u8>> {
            let b = super::read_up_to(&mut self.r, n)
                .map_err(|e| format!("pickle truncated at byte {} ({e})", self.pos))?;
            self.pos += n as u64;
            Ok(b)
        }
        fn u8(&mut self) -> Res<u8> {
            Ok(self.bytes(1)?[0])
        }
        fn u16(&mut self) -> Res<u16> {
            Ok(u16::from_le_bytes(self.bytes(2)?.try_into().unwrap()))
        }
        fn u32(&mut self) -> Res<u32> {
            Ok(u32::from_le_bytes(self.bytes(4)?.try_into().unwrap()))
        }
        fn u64(&mut self) -> Res<u64> {
            Ok(u64::from_le_bytes(self.bytes(8)?.try_into().unwrap()))
        }
        fn line(&mut self) -> Res<String> {
            let mut s = Vec::new();
            loop {
                let c = self.u8()?;
                if c == b'\n' {
                    break;
                }
                s.push(c);
            }
            Ok(String::from_utf8_lossy(&s).into_owned())
        }
        fn pop(&mut self) -> Res<Value> {
            self.stack
                .pop()
                .ok_or_else(|| format!("pickle stack underflow at byte {}", self.pos))
        }
        fn pop_mark(&mut self) -> Res<Vec<Value>> {
            let at = self
                .stack
                .iter()
                .rposition(|v| matches!(v, Value::Mark))
                .ok_or_else(|| format!("pickle: no MARK at byte {}", self.pos))?;
            let items = self.stack.split_off(at + 1);
            self.stack.pop();
            Ok(items)
        }
        fn top(&mut self) -> Res<&mut Value> {
            let p = self.pos;
            self.stack
                .last_mut()
                .ok_or_else(|| format!("pickle stack empty at byte {p}"))
        }
        fn string(&mut self, n: usize) -> Res<Value> {
            let b = self.bytes(n)?;
            let s = String::from_utf8(b).map_err(|_| "pickle: invalid UTF-8 string".to_string())?;
            Ok(Value::Str(s.into()))
        }
        fn memoize(&mut self, k: u32) -> Res<()> {
            let mut v = self
                .stack
                .last()
                .cloned()
                .ok_or("pickle: memoize on an empty stack")?;
            // NumPy memoizes every array's raw bytes but never refers to them again; keeping
            // them would hold the whole file in memory twice.
            if matches!(&v, Value::Bytes(b) if b.len() > 1 << 16) {
                v = Value::Mark;
            }
            self.memo.insert(k, v);
            Ok(())
        }
        fn get(&mut self, k: u32) -> Res<()> {
            let v = self
                .memo
                .get(&k)
                .cloned()
                .ok_or_else(|| format!("pickle: memo key {k} unset"))?;
            if matches!(v, Value::Mark) {
                return Err(format!("pickle refers to the large byte string {k} twice"));
            }
            self.stack.push(v);
            Ok(())
        }

        fn run(&mut self) -> Res<Value> {
            loop {
                let op = self.u8()?;
                match op {
                    0x80 => {
                        let p = self.u8()?;
                        if p > 5 {
                            return Err(format!("pickle protocol {p} not supported"));
                        }
                    }
                    0x95 => {
                        self.u64()?; // FRAME length: frames are just a buffering hint
                    }
                    b'.' => return self.pop(),
                    b'(' => self.stack.push(Value::Mark),
                    b')' => self.stack.push(Value::Tuple(Rc::new(Vec::new()))),
                    b']' => self
                        .stack
                        .push(Value::List(Rc::new(RefCell::new(Vec::new())))),
                    b'}' => self
                        .stack
                        .push(Value::Dict(Rc::new(RefCell::new(Vec::new())))),
                    b'N' => self.stack.push(Value::None),
                    0x88 => self.stack.push(Value::Bool(true)),
                    0x89 => self.stack.push(Value::Bool(false)),
                    b'K' => {
                        let v = self.u8()?;
                        self.stack.push(Value::Int(v as i64))
                    }
                    b'M' => {
                        let v = self.u16()?;
                        self.stack.push(Value::Int(v as i64))
                    }
                    b'J' => {
                        let v = self.u32()? as i32;
                        self.stack.push(Value::Int(v as i64))
                    }
                    0x8a => {
                        let n = self.u8()? as usize;
                        let b = self.bytes(n)?;
                        if n > 8 {
                            return Err("pickle: LONG1 wider than 64 bits".into());
                        }
                        let mut v: i64 = 0;
                        for (i, &x) in b.iter().enumerate() {
                            v |= (x as i64) << (8 * i);
                        }
                        if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                            v -= 1i64 << (8 * n);
                        }
                        self.stack.push(Value::Int(v))
                    }
                    b'I' => {
                        let l = self.line()?;
                        let v = match l.as_str() {
                            "00" => Value::Bool(false),
                            "01" => Value::Bool(true),
                            _ => Value::Int(l.parse().map_err(|_| format!("pickle: INT {l:?}"))?),
                        };
                        self.stack.push(v)
                    }
                    b'G' => {
                        let v = f64::from_be_bytes(self.bytes(8)?.try_into().unwrap());
                        self.stack.push(Value::Float(v))
                    }
                    0x8c => {
                        let n = self.u8()? as usize;
                        let v = self.string(n)?;
                        self.stack.push(v)
                    }
                    b'X' => {
                        let n = self.u32()? as usize;
                        let v = self.string(n)?;
                        self.stack.push(v)
                    }
                    0x8d => {
                        let n = self.u64()? as usize;
                        let v = self.string(n)?;
                        self.stack.push(v)
                    }
                    // Python 2 str (SHORT_BINSTRING / BINSTRING): raw bytes, as latin1 loads.
                    b'U' | b'C' => {
                        let n = self.u8()? as usize;
                        let b = self.bytes(n)?;
                        self.stack.push(Value::Bytes(Rc::new(b)))
                    }
                    b'T' | b'B' => {
                        let n = self.u32()? as usize;
                        let b = self.bytes(n)?;
                        self.stack.push(Value::Bytes(Rc::new(b)))
                    }
                    0x8e | 0x96 => {
                        let n = self.u64()? as usize;
                        let b = self.bytes(n)?;
                        self.stack.push(Value::Bytes(Rc::new(b)))
                    }
                    0x85 => {
                        let a = self.pop()?;
                        self.stack.push(Value::Tuple(Rc::new(vec![a])))
                    }
                    0x86 => {
                        let b = self.pop()?;
                        let a = self.pop()?;
                        self.stack.push(Value::Tuple(Rc::new(vec![a, b])))
                    }
                    0x87 => {
                        let c = self.pop()?;
                        let b = self.pop()?;
                        let a = self.pop()?;
                        self.stack.push(Value::Tuple(Rc::new(vec![a, b, c])))
                    }
                    b't' => {
                        let items = self.pop_mark()?;
                        self.stack.push(Value::Tuple(Rc::new(items)))
                    }
                    b'l' => {
                        let items = self.pop_mark()?;
                        self.stack.push(Value::List(Rc::new(RefCell::new(items))))
                    }
                    b'a' => {
                        let v = self.pop()?;
                        match self.top()? {
                            Value::List(l) => l.borrow_mut().push(v),
                            o => return Err(format!("pickle: APPEND to a {}", kind_name(o))),
                        }
                    }
                    b'e' => {
                        let items = self.pop_mark()?;
                        match self.top()? {
                            Value::List(l) => l.borrow_mut().extend(items),
                            o => return Err(format!("pickle: APPENDS to a {}", kind_name(o))),
                        }
                    }
                    b's' => {
                        let v = self.pop()?;
                        let k = self.pop()?;
                        match self.top()? {
                            Value::Dict(d) => d.borrow_mut().push((k, v)),
                            o => return Err(format!("pickle: SETITEM on a {}", kind_name(o))),
                        }
                    }
                    b'u' => {
                        let items = self.pop_mark()?;
                        match self.top()? {
                            Value::Dict(d) => {
                                let mut d = d.borrow_mut();
                                for kv in items.chunks_exact(2) {
                                    d.push((kv[0].clone(), kv[1].clone()));
                                }
                            }
                            o => return Err(format!("pickle: SETITEMS on a {}", kind_name(o))),
                        }
                    }
                    b'c' => {
                        let m = self.line()?;
                        let n = self.line()?;
                        self.stack.push(Value::Global(m.into(), n.into()))
                    }
                    0x93 => {
                        let n = self.pop()?;
                        let m = self.pop()?;
                        match (m, n) {
                            (Value::Str(m), Value::Str(n)) => self.stack.push(Value::Global(m, n)),
                            _ => return Err("pickle: STACK_GLOBAL needs two strings".into()),
                        }
                    }
                    b'R' | 0x81 => {
                        let args = self.pop()?;
                        let f = self.pop()?;
                        let v = reduce(f, args)?;
                        self.stack.push(v)
                    }
                    b'b' => {
                        let state = self.pop()?;
                        let obj = self.top()?.clone();
                        build(&obj, state)?;
                    }
                    0x94 => {
                        let k = self.memo.len() as u32;
                        self.memoize(k)?
                    }
                    b'q' => {
                        let k = self.u8()? as u32;
                        self.memoize(k)?
                    }
                    b'r' => {
                        let k = self.u32()?;
                        self.memoize(k)?
                    }
                    b'p' => {
                        let k = self.line()?;
                        let k = k.parse().map_err(|_| format!("pickle: PUT {k:?}"))?;
                        self.memoize(k)?
                    }
                    b'h' => {
                        let k = self.u8()? as u32;
                        self.get(k)?
                    }
                    b'j' => {
                        let k = self.u32()?;
                        self.get(k)?
                    }
                    b'g' => {
                        let k = self.line()?;
                        let k = k.parse().map_err(|_| format!("pickle: GET {k:?}"))?;
                        self.get(k)?
                    }
                    b'0' => {
                        self.pop()?;
                    }
                    b'2' => {
                        let v = self.top()?.clone();
                        self.stack.push(v)
                    }
                    op => {
                        return Err(format!(
                            "pickle opcode 0x{op:02x} at byte {} not supported",
                            self.pos - 1
                        ))
                    }
                }
            }
        }
    }

    fn tuple(v: &Value) -> Res<&[Value]> {
        match v {
            Value::Tuple(t) => Ok(t),
            o => Err(format!("expected a tuple, found a {}", kind_name(o))),
        }
    }

    fn reduce(f: Value, args: Value) -> Res<Value> {
        let Value::Global(m, n) = &f else {
            return Err(format!("pickle: REDUCE on a {}", kind_name(&f)));
        };
        let args = tuple(&args)?;
        let numpy_core = matches!(
            &**m,
            "numpy.core.multiarray" | "numpy._core.multiarray" | "numpy.core._multiarray_umath"
        );
        match (&**m, &**n) {
            (_, "_reconstruct") if numpy_core => {
                Ok(Value::Array(Rc::new(RefCell::new(Array::default()))))
            }
            ("numpy", "dtype") => {
                let Some(Value::Str(kind)) = args.first() else {
                    return Err("pickle: numpy.dtype without a type string".into());
                };
                Ok(Value::Dtype(Rc::new(RefCell::new(Dtype {
                    kind: kind.to_string(),
                    big_endian: false,
                }))))
            }
            ("_codecs", "encode") => match args.first() {
                Some(Value::Str(s)) => Ok(Value::Bytes(Rc::new(
                    s.chars().map(|c| c as u32 as u8).collect(),
                ))),
                _ => Err("pickle: _codecs.encode without a string".into()),
            },
            _ => Err(format!("pickle: unsupported callable {m}.{n}")),
        }
    }

    fn as_usize(v: &Value) -> Res<usize> {
        match v {
            Value::Int(i) if *i >= 0 => Ok(*i as usize),
            o => Err(format!("expected a dimension, found {o:?}")),
        }
    }

    fn build(obj: &Value, state: Value) -> Res<()> {
        match obj {
            Value::Dtype(d) => {
                let s = tuple(&state)?;
                if let Some(Value::Str(e)) = s.get(1) {
                    d.borrow_mut().big_endian = &**e == ">";
                }
                Ok(())
            }
            Value::Array(a) => {
                let s = tuple(&state)?;
                // (version, shape, dtype, is_fortran, data); version 1 has five items.
                let s = if s.len() == 5 { &s[1..] } else { s };
                let [shape, dtype, fortran, data] = s else {
                    return Err(format!("ndarray state has {} items", s.len()));
                };
                let mut a = a.borrow_mut();
                a.shape = tuple(shape)?
                    .iter()
                    .map(as_usize)
                    .collect::<Res<Vec<_>>>()?;
                a.dtype = match dtype {
                    Value::Dtype(d) => Some(d.clone()),
                    o => return Err(format!("ndarray dtype is a {}", kind_name(o))),
                };
                a.fortran = matches!(fortran, Value::Bool(true) | Value::Int(1));
                match data {
                    Value::Bytes(b) => a.raw = Some(b.clone()),
                    Value::Str(s) => a.raw = Some(Rc::new(s.chars().map(|c| c as u8).collect())),
                    Value::List(l) => a.objects = Some(l.borrow().clone()),
                    o => return Err(format!("ndarray data is a {}", kind_name(o))),
                }
                Ok(())
            }
            o => Err(format!("pickle: BUILD on a {}", kind_name(o))),
        }
    }

    pub fn load(r: &mut impl Read) -> Res<Value> {
        Machine {
            r,
            stack: Vec::new(),
            memo: HashMap::new(),
            pos: 0,
        }
        .run()
    }

    fn float_image(v: &Value, i: usize) -> Res<DepthImage> {
        let Value::Array(a) = v else {
            return Err(format!("element {i} is a {}, not an ndarray", kind_name(v)));
        };
        let mut a = a.borrow_mut();
        let raw = a.raw.take();
        let d = a
            .dtype
            .as_ref()
            .ok_or(format!("element {i} has no dtype"))?;
        let d = d.borrow();
        let (num, _) = numeric(&format!("<{}", d.kind)).map_err(|e| format!("element {i}: {e}"))?;
        let shape = match a.shape.as_slice() {
            [h, w] => [*h, *w],
            [h, w, 1] => [*h, *w],
            s => return Err(format!("element {i} has shape {s:?}, expected (h, w)")),
        };
        let raw = raw.ok_or(format!("element {i} has no data (or appears twice)"))?;
        let count = shape[0] * shape[1];
        let size = match num {
            Num::F4 => 4,
            Num::F8 => 8,
        };
        if raw.len() != count * size {
            return Err(format!(
                "element {i}: shape {:?} needs {} bytes, found {}",
                a.shape,
                count * size,
                raw.len()
            ));
        }
        let mut data = decode_floats(&raw, num, d.big_endian);
        drop(raw);
        if a.fortran {
            data = fortran_to_c(&shape, data);
        }
        Ok(DepthImage::new(shape[0], shape[1], data))
    }

    pub fn object_array_to_images(v: Value) -> Res<Vec<DepthImage>> {
        let Value::Array(a) = v else {
            return Err(format!("pickle holds a {}, not an ndarray", kind_name(&v)));
        };
        let a = a.borrow();
        let objs = a
            .objects
            .as_ref()
            .ok_or("the object array carries no element list")?;
        objs.iter()
            .enumerate()
            .map(|(i, o)| float_image(o, i))
            .collect()
    }

    // -- writer: protocol 3, no memo, as simple as Python accepts --------------------------

    fn int(w: &mut impl Write, v: i64) -> std::io::Result<()> {
        if (0..256).contains(&v) {
            w.write_all(&[b'K', v as u8])
        } else if (0..65536).contains(&v) {
            w.write_all(b"M")?;
            w.write_all(&(v as u16).to_le_bytes())
        } else if (i32::MIN as i64..=i32::MAX as i64).contains(&v) {
            w.write_all(b"J")?;
            w.write_all(&(v as i32).to_le_bytes())
        } else {
            w.write_all(&[0x8a, 8])?;
            w.write_all(&v.to_le_bytes())
        }
    }

    fn unicode(w: &mut impl Write, s: &str) -> std::io::Result<()> {
        w.write_all(b"X")?;
        w.write_all(&(s.len() as u32).to_le_bytes())?;
        w.write_all(s.as_bytes())
    }

    fn shape_tuple(w: &mut impl Write, shape: &[usize]) -> std::io::Result<()> {
        w.write_all(b"(")?;
        for &d in shape {
            int(w, d as i64)?;
        }
        w.write_all(b"t")
    }

    /// `_reconstruct(ndarray, (0,), b'b')` then the `(1, shape, dtype(kind), False, ` prefix
    /// of the state tuple; the caller writes the data and `tb`.
    fn array_head(
        w: &mut impl Write,
        shape: &[usize],
        kind: &str,
        order: &str,
        flags: i64,
    ) -> std::io::Result<()> {
        w.write_all(b"cnumpy.core.multiarray\n_reconstruct\n")?;
        w.write_all(b"cnumpy\nndarray\n")?;
        int(w, 0)?;
        w.write_all(&[0x85])?; // (0,)
        w.write_all(&[b'C', 1, b'b'])?;
        w.write_all(&[0x87, b'R'])?;
        w.write_all(b"(")?;
        int(w, 1)?;
        shape_tuple(w, shape)?;
        w.write_all(b"cnumpy\ndtype\n")?;
        unicode(w, kind)?;
        w.write_all(&[0x89, 0x88, 0x87, b'R'])?; // (kind, False, True) -> dtype
        w.write_all(b"(")?;
        int(w, 3)?;
        unicode(w, order)?;
        w.write_all(b"NNN")?;
        int(w, -1)?;
        int(w, -1)?;
        int(w, flags)?;
        w.write_all(b"tb")?; // dtype.__setstate__
        w.write_all(&[0x89]) // not Fortran-ordered
    }

    pub fn dump_object_array(w: &mut impl Write, maps: &[DepthImage]) -> std::io::Result<()> {
        w.write_all(&[0x80, 3])?;
        array_head(w, &[maps.len()], "O8", "|", 63)?;
        w.write_all(b"]")?;
        for m in maps {
            array_head(w, &[m.height, m.width], "f4", "<", 0)?;
            let n = m.data.len() * 4;
            if n < 256 {
                w.write_all(&[b'C', n as u8])?;
            } else {
                w.write_all(b"B")?;
                w.write_all(&u32::try_from(n).expect("map under 4 GiB").to_le_bytes())?;
            }
            for v in &m.data {
                w.write_all(&v.to_le_bytes())?;
            }
            w.write_all(b"tb")?;
            w.write_all(b"a")?;
        }
        w.write_all(b"tb.")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_round_trips() {
        let b = header_bytes("<f4", &[3, 4, 5]);
        assert_eq!(b.len() % 64, 0);
        let h = read_header(&mut &b[..]).unwrap();
        assert_eq!(h.descr, "<f4");
        assert_eq!(h.shape, vec![3, 4, 5]);
        assert!(!h.fortran);
        let h = read_header(&mut &header_bytes("|O", &[7])[..]).unwrap();
        assert_eq!(h.shape, vec![7]);
    }

    #[test]
    fn pickle_round_trips_in_process() {
        let maps = vec![
            DepthImage::new(2, 3, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
            DepthImage::new(1, 70, (0..70).map(|i| i as f32).collect()),
        ];
        let mut buf = Vec::new();
        pickle::dump_object_array(&mut buf, &maps).unwrap();
        let v = pickle::load(&mut &buf[..]).unwrap();
        assert_eq!(pickle::object_array_to_images(v).unwrap(), maps);
    }

    #[test]
    fn fortran_order_is_transposed() {
        // 2x3 C array [[0,1,2],[3,4,5]] stored column-major: 0,3,1,4,2,5.
        let c = fortran_to_c(&[2, 3], vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
        assert_eq!(c, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    }
}
