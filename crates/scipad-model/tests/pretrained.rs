//! Loading torchvision-named ResNet weights.
//!
//! Nothing can be downloaded, so the tests write weight files themselves with torchvision's
//! parameter names and shapes (at the tiny width, generated here from torchvision's layer
//! layout independently of our module tree), load them, and check that every tensor arrived
//! where it belongs.

use std::collections::BTreeMap;
use std::path::Path;

use burn::store::{bridge, ModuleSnapshot};
use burn::tensor::{Device, Distribution, Tensor};
use scipad_model::pretrained::{load_resnet_weights, PretrainedError};
use scipad_model::resnet::{ModelSize, ResnetDepth, ResnetEncoder, ResnetEncoderConfig};

/// One entry of a torchvision state dict: f32 values, or the i64 `num_batches_tracked`.
#[derive(Clone)]
enum Entry {
    F32(Vec<usize>, Vec<f32>),
    I64(i64),
}

/// torchvision's `resnet18` / `resnet50` state dict at base width `w` (3 input channels),
/// `fc` included, with distinct deterministic values in every tensor.
fn torchvision_state_dict(depth: ResnetDepth, w: usize) -> BTreeMap<String, Entry> {
    let mut names: Vec<(String, Vec<usize>)> = Vec::new();
    let bn = |names: &mut Vec<(String, Vec<usize>)>, p: &str, c: usize| {
        for field in ["weight", "bias", "running_mean", "running_var"] {
            names.push((format!("{p}.{field}"), vec![c]));
        }
        names.push((format!("{p}.num_batches_tracked"), vec![]));
    };
    names.push(("conv1.weight".into(), vec![w, 3, 7, 7]));
    bn(&mut names, "bn1", w);
    let (blocks, expansion) = match depth {
        ResnetDepth::Resnet18 => ([2, 2, 2, 2], 1),
        ResnetDepth::Resnet50 => ([3, 4, 6, 3], 4),
    };
    let mut inplanes = w;
    for (l, &n) in blocks.iter().enumerate() {
        let planes = w << l;
        for b in 0..n {
            let p = format!("layer{}.{b}", l + 1);
            match depth {
                ResnetDepth::Resnet18 => {
                    names.push((format!("{p}.conv1.weight"), vec![planes, inplanes, 3, 3]));
                    bn(&mut names, &format!("{p}.bn1"), planes);
                    names.push((format!("{p}.conv2.weight"), vec![planes, planes, 3, 3]));
                    bn(&mut names, &format!("{p}.bn2"), planes);
                }
                ResnetDepth::Resnet50 => {
                    names.push((format!("{p}.conv1.weight"), vec![planes, inplanes, 1, 1]));
                    bn(&mut names, &format!("{p}.bn1"), planes);
                    names.push((format!("{p}.conv2.weight"), vec![planes, planes, 3, 3]));
                    bn(&mut names, &format!("{p}.bn2"), planes);
                    names.push((format!("{p}.conv3.weight"), vec![planes * 4, planes, 1, 1]));
                    bn(&mut names, &format!("{p}.bn3"), planes * 4);
                }
            }
            if b == 0 && (l > 0 || inplanes != planes * expansion) {
                names.push((
                    format!("{p}.downsample.0.weight"),
                    vec![planes * expansion, inplanes, 1, 1],
                ));
                bn(&mut names, &format!("{p}.downsample.1"), planes * expansion);
            }
            inplanes = planes * expansion;
        }
    }
    names.push(("fc.weight".into(), vec![1000, inplanes]));
    names.push(("fc.bias".into(), vec![1000]));

    names
        .into_iter()
        .enumerate()
        .map(|(k, (name, shape))| {
            if name.ends_with("num_batches_tracked") {
                return (name, Entry::I64(k as i64));
            }
            let n: usize = shape.iter().product();
            let positive = name.ends_with("running_var");
            let values = (0..n)
                .map(|i| {
                    let v = ((k * 7919 + i * 104_729) as f32 * 0.001).sin();
                    if positive {
                        v.abs() + 0.5
                    } else {
                        v
                    }
                })
                .collect();
            (name, Entry::F32(shape, values))
        })
        .collect()
}

/// Writes a `.safetensors` file: u64 header length, JSON header, little-endian data.
fn write_safetensors(path: &Path, tensors: &BTreeMap<String, Entry>) {
    let mut header = Vec::new();
    let mut data: Vec<u8> = Vec::new();
    for (name, entry) in tensors {
        let start = data.len();
        let (dtype, shape) = match entry {
            Entry::F32(shape, values) => {
                data.extend(values.iter().flat_map(|v| v.to_le_bytes()));
                ("F32", shape.clone())
            }
            Entry::I64(v) => {
                data.extend(v.to_le_bytes());
                ("I64", vec![])
            }
        };
        header.push(format!(
            "\"{name}\":{{\"dtype\":\"{dtype}\",\"shape\":{shape:?},\"data_offsets\":[{start},{}]}}",
            data.len()
        ));
    }
    let mut header = format!("{{{}}}", header.join(",")).into_bytes();
    while header.len() % 8 != 0 {
        header.push(b' ');
    }
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header);
    bytes.extend(data);
    std::fs::write(path, bytes).unwrap();
}

/// Bitwise CRC-32 (IEEE), as zip entries need.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// An uncompressed ("stored") zip archive, the container `torch.save` writes.
fn zip_stored(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, data) in entries {
        let offset = out.len() as u32;
        let crc = crc32(data);
        let len = data.len() as u32;
        let common = |v: &mut Vec<u8>| {
            v.extend(20u16.to_le_bytes()); // version needed
            v.extend(0u16.to_le_bytes()); // flags
            v.extend(0u16.to_le_bytes()); // method: stored
            v.extend(0u16.to_le_bytes()); // time
            v.extend(0x21u16.to_le_bytes()); // date: 1980-01-01
            v.extend(crc.to_le_bytes());
            v.extend(len.to_le_bytes());
            v.extend(len.to_le_bytes());
            v.extend((name.len() as u16).to_le_bytes());
            v.extend(0u16.to_le_bytes()); // extra length
        };
        out.extend(0x0403_4b50u32.to_le_bytes());
        common(&mut out);
        out.extend(name.as_bytes());
        out.extend(data);

        central.extend(0x0201_4b50u32.to_le_bytes());
        central.extend(20u16.to_le_bytes()); // version made by
        common(&mut central);
        central.extend(0u16.to_le_bytes()); // comment length
        central.extend(0u16.to_le_bytes()); // disk
        central.extend(0u16.to_le_bytes()); // internal attributes
        central.extend(0u32.to_le_bytes()); // external attributes
        central.extend(offset.to_le_bytes());
        central.extend(name.as_bytes());
    }
    let cd_offset = out.len() as u32;
    let cd_len = central.len() as u32;
    out.extend(central);
    out.extend(0x0605_4b50u32.to_le_bytes());
    out.extend(0u16.to_le_bytes());
    out.extend(0u16.to_le_bytes());
    out.extend((entries.len() as u16).to_le_bytes());
    out.extend((entries.len() as u16).to_le_bytes());
    out.extend(cd_len.to_le_bytes());
    out.extend(cd_offset.to_le_bytes());
    out.extend(0u16.to_le_bytes());
    out
}

/// Pickle protocol 2 opcodes for a `torch.save`d state dict.
struct Pickle(Vec<u8>);

impl Pickle {
    fn unicode(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
    }
    fn global(&mut self, module: &str, name: &str) {
        self.0.push(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
    }
    fn int(&mut self, v: usize) {
        self.0.push(b'J');
        self.0.extend((v as i32).to_le_bytes());
    }
    fn tuple(&mut self, values: &[usize]) {
        self.0.push(b'(');
        for &v in values {
            self.int(v);
        }
        self.0.push(b't');
    }
}

/// Writes a PyTorch 1.6+ `.pth` (zip of `archive/data.pkl` + `archive/data/<key>`) holding
/// `tensors` as a state dict, the layout `torch.save(model.state_dict(), path)` produces.
fn write_pth(path: &Path, tensors: &BTreeMap<String, Entry>) {
    let mut p = Pickle(vec![0x80, 2]);
    p.0.push(b'}'); // EMPTY_DICT
    p.0.push(b'('); // MARK
    let mut storages = Vec::new();
    for (k, (name, entry)) in tensors.iter().enumerate() {
        let (storage, shape, bytes): (&str, Vec<usize>, Vec<u8>) = match entry {
            Entry::F32(shape, values) => (
                "FloatStorage",
                shape.clone(),
                values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
            Entry::I64(v) => ("LongStorage", vec![], v.to_le_bytes().to_vec()),
        };
        let numel: usize = shape.iter().product();
        let mut stride = vec![1usize; shape.len()];
        for d in (0..shape.len().saturating_sub(1)).rev() {
            stride[d] = stride[d + 1] * shape[d + 1];
        }
        p.unicode(name);
        p.global("torch._utils", "_rebuild_tensor_v2");
        p.0.push(b'(');
        p.0.push(b'(');
        p.unicode("storage");
        p.global("torch", storage);
        p.unicode(&k.to_string());
        p.unicode("cpu");
        p.int(numel);
        p.0.push(b't');
        p.0.push(b'Q'); // BINPERSID
        p.int(0); // storage offset
        p.tuple(&shape);
        p.tuple(&stride);
        p.0.push(0x89); // requires_grad = False
        p.global("collections", "OrderedDict");
        p.0.push(b')');
        p.0.push(b'R'); // backward hooks = OrderedDict()
        p.0.push(b't');
        p.0.push(b'R'); // _rebuild_tensor_v2(...)
        storages.push((format!("archive/data/{k}"), bytes));
    }
    p.0.push(b'u'); // SETITEMS
    p.0.push(b'.'); // STOP
    let mut entries = vec![
        ("archive/data.pkl".to_string(), p.0),
        ("archive/byteorder".to_string(), b"little".to_vec()),
    ];
    entries.extend(storages);
    entries.push(("archive/version".to_string(), b"3\n".to_vec()));
    std::fs::write(path, zip_stored(&entries)).unwrap();
}

/// torchvision name of an encoder path (independent of the loader's own mapping).
fn source_of(target: &str) -> String {
    target
        .replace(".gamma", ".weight")
        .replace(".beta", ".bias")
}

/// Checks every encoder tensor against the file: equal values, conv1 repeated and divided.
fn assert_every_tensor_arrived(
    encoder: &ResnetEncoder,
    file: &BTreeMap<String, Entry>,
    repeat: usize,
) {
    let tensors = encoder.collect(None, None, false);
    assert!(!tensors.is_empty());
    for tensor in &tensors {
        let name = source_of(&tensor.name);
        let Some(Entry::F32(shape, values)) = file.get(&name) else {
            panic!("encoder tensor {} has no f32 source {name}", tensor.name);
        };
        let got: Vec<f32> = bridge::to_data(tensor)
            .unwrap()
            .try_into_vec_as::<f32>()
            .unwrap();
        let expected: Vec<f32> = if name == "conv1.weight" && repeat > 1 {
            let per_out = values.len() / shape[0];
            values
                .chunks(per_out)
                .flat_map(|k| {
                    std::iter::repeat_n(k, repeat)
                        .flatten()
                        .map(|v| v / repeat as f32)
                })
                .collect()
        } else {
            values.clone()
        };
        assert_eq!(got, expected, "{} <- {name}", tensor.name);
    }
}

fn tiny_encoder(depth: ResnetDepth, in_channels: usize, num_layers: usize) -> ResnetEncoder {
    ResnetEncoderConfig::preset(depth, ModelSize::Tiny, in_channels)
        .with_num_layers(num_layers)
        .init(&Device::flex())
}

#[test]
fn safetensors_resnet18_loads_every_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet18.safetensors");
    let file = torchvision_state_dict(ResnetDepth::Resnet18, 16);
    write_safetensors(&path, &file);

    let mut encoder = tiny_encoder(ResnetDepth::Resnet18, 3, 4);
    let report = load_resnet_weights(&mut encoder, &path).unwrap();
    assert_every_tensor_arrived(&encoder, &file, 1);
    // 20 conv/bn modules x their tensors: every f32 tensor but fc is used.
    let f32_tensors = file
        .values()
        .filter(|e| matches!(e, Entry::F32(..)))
        .count();
    assert_eq!(report.loaded.len(), f32_tensors - 2);
    assert!(report.ignored.contains(&"fc.weight".to_string()));
    assert!(report.ignored.contains(&"fc.bias".to_string()));
    assert!(report
        .ignored
        .iter()
        .any(|n| n.ends_with("num_batches_tracked")));
    assert!(report
        .to_string()
        .contains("layer4.1.bn2.gamma <- layer4.1.bn2.weight"));

    // The loaded network runs and uses the loaded statistics (inference mode).
    let x = Tensor::<4>::random(
        [1, 3, 64, 64],
        Distribution::Uniform(0.0, 1.0),
        &Device::flex(),
    );
    let out = encoder.forward(x).unwrap();
    let v: f32 = out[4].clone().abs().mean().into_scalar();
    assert!(v.is_finite());
}

#[test]
fn pth_resnet18_loads_every_tensor_into_a_six_channel_encoder() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet18-f37072fd.pth");
    let file = torchvision_state_dict(ResnetDepth::Resnet18, 16);
    write_pth(&path, &file);

    let mut encoder = tiny_encoder(ResnetDepth::Resnet18, 6, 4);
    let report = load_resnet_weights(&mut encoder, &path).unwrap();
    assert_every_tensor_arrived(&encoder, &file, 2);
    assert!(report.ignored.contains(&"fc.weight".to_string()));
}

#[test]
fn pth_resnet50_loads_every_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet50.pth");
    let file = torchvision_state_dict(ResnetDepth::Resnet50, 16);
    write_pth(&path, &file);
    let mut encoder = tiny_encoder(ResnetDepth::Resnet50, 3, 4);
    let report = load_resnet_weights(&mut encoder, &path).unwrap();
    assert_every_tensor_arrived(&encoder, &file, 1);
    assert_eq!(
        report.loaded.len(),
        encoder.collect(None, None, false).len()
    );
}

#[test]
fn six_channel_conv1_is_the_rgb_kernel_duplicated_and_halved() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet18.safetensors");
    let file = torchvision_state_dict(ResnetDepth::Resnet18, 16);
    write_safetensors(&path, &file);

    let mut encoder = tiny_encoder(ResnetDepth::Resnet18, 6, 4);
    let report = load_resnet_weights(&mut encoder, &path).unwrap();
    assert_every_tensor_arrived(&encoder, &file, 2);
    let conv1 = report
        .loaded
        .iter()
        .find(|t| t.target == "conv1.weight")
        .unwrap();
    assert_eq!(
        (conv1.repeated, conv1.shape.clone()),
        (2, vec![16, 6, 7, 7])
    );

    // A pair of identical frames then gives the 3-channel network's stem response.
    let mut rgb = tiny_encoder(ResnetDepth::Resnet18, 3, 4);
    load_resnet_weights(&mut rgb, &path).unwrap();
    let x = Tensor::<4>::random(
        [1, 3, 64, 64],
        Distribution::Uniform(0.0, 1.0),
        &Device::flex(),
    );
    let a = rgb.forward(x.clone()).unwrap();
    let b = encoder.forward(Tensor::cat(vec![x.clone(), x], 1)).unwrap();
    // 294 products of halved weights against 147 of whole ones, then batch norm over one
    // image (which divides by a small spread): float32 rounding differs by up to ~2e-4
    // relative on random inputs (1.5e-4 was seen in CI), so allow 1e-3.
    a[0].to_data().assert_approx_eq::<f32>(
        &b[0].to_data(),
        burn::tensor::Tolerance::rel_abs(1e-3, 1e-4),
    );
}

#[test]
fn resnet50_without_layer4_ignores_layer4() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet50.safetensors");
    let file = torchvision_state_dict(ResnetDepth::Resnet50, 16);
    write_safetensors(&path, &file);

    let mut encoder = tiny_encoder(ResnetDepth::Resnet50, 3, 3);
    let report = load_resnet_weights(&mut encoder, &path).unwrap();
    assert_every_tensor_arrived(&encoder, &file, 1);
    assert!(report
        .loaded
        .iter()
        .all(|t| !t.target.starts_with("layer4")));
    assert!(report
        .ignored
        .contains(&"layer4.2.conv3.weight".to_string()));
    assert!(report
        .loaded
        .iter()
        .any(|t| t.target == "layer3.0.downsample.1.running_var"));
}

#[test]
fn missing_and_wrong_shape_tensors_are_named_with_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut file = torchvision_state_dict(ResnetDepth::Resnet18, 16);
    file.remove("layer2.0.downsample.1.running_var");
    let path = dir.path().join("missing.safetensors");
    write_safetensors(&path, &file);
    let mut encoder = tiny_encoder(ResnetDepth::Resnet18, 3, 4);
    let before = bridge::to_data(&encoder.collect(None, None, false)[0]).unwrap();
    let err = load_resnet_weights(&mut encoder, &path).unwrap_err();
    let message = err.to_string();
    assert!(matches!(err, PretrainedError::Missing { .. }), "{message}");
    assert!(
        message.contains("layer2.0.downsample.1.running_var"),
        "{message}"
    );
    assert!(message.contains("missing.safetensors"), "{message}");
    // Nothing was written.
    assert_eq!(
        before,
        bridge::to_data(&encoder.collect(None, None, false)[0]).unwrap()
    );

    // Full-width ResNet-18 file into a tiny encoder: the first shape mismatch is reported.
    let file = torchvision_state_dict(ResnetDepth::Resnet18, 32);
    let path = dir.path().join("wide.safetensors");
    write_safetensors(&path, &file);
    let err = load_resnet_weights(&mut encoder, &path).unwrap_err();
    let message = err.to_string();
    assert!(
        matches!(err, PretrainedError::WrongShape { .. }),
        "{message}"
    );
    assert!(
        message.contains("wide.safetensors") && message.contains("[32, 3, 7, 7]"),
        "{message}"
    );

    // Wrong architecture: a ResNet-18 file into a ResNet-50 encoder.
    let err = load_resnet_weights(
        &mut tiny_encoder(ResnetDepth::Resnet50, 3, 4),
        &dir.path().join("missing.safetensors"),
    )
    .unwrap_err();
    assert!(err.to_string().contains("layer1.0"), "{err}");
}

#[test]
fn unreadable_files_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let mut encoder = tiny_encoder(ResnetDepth::Resnet18, 3, 4);
    let err = load_resnet_weights(&mut encoder, &dir.path().join("absent.pth")).unwrap_err();
    assert!(
        err.to_string().contains("absent.pth") && err.to_string().contains("no such file"),
        "{err}"
    );

    let path = dir.path().join("weights.npz");
    std::fs::write(&path, b"x").unwrap();
    let err = load_resnet_weights(&mut encoder, &path).unwrap_err();
    assert!(
        matches!(err, PretrainedError::UnknownFormat { .. }),
        "{err}"
    );

    let path = dir.path().join("garbage.safetensors");
    std::fs::write(&path, b"not a safetensors file").unwrap();
    let err = load_resnet_weights(&mut encoder, &path).unwrap_err();
    assert!(
        matches!(err, PretrainedError::Read { .. })
            && err.to_string().contains("garbage.safetensors"),
        "{err}"
    );

    let path = dir.path().join("garbage.pth");
    std::fs::write(&path, b"not a pickle").unwrap();
    let err = load_resnet_weights(&mut encoder, &path).unwrap_err();
    assert!(
        matches!(err, PretrainedError::Read { .. }) && err.to_string().contains("garbage.pth"),
        "{err}"
    );
}
