//! Choosing the burn backend at run time.
//!
//! burn 0.22 picks the backend from the device; a binary holds flex and ndarray always, and
//! wgpu, cuda and cpu (cubecl's CPU JIT) when built with those features. A backend that was
//! not compiled in, or that finds no device, is a [`TrainError::Backend`], never a panic.

use burn::tensor::{Device, Tensor};

use crate::config::BackendKind;
use crate::error::{Result, TrainError};

/// Backends compiled into this binary.
pub fn compiled_backends() -> Vec<BackendKind> {
    let mut v = vec![BackendKind::Flex, BackendKind::Ndarray];
    if cfg!(feature = "wgpu") {
        v.push(BackendKind::Wgpu);
    }
    if cfg!(feature = "cuda") {
        v.push(BackendKind::Cuda);
    }
    if cfg!(feature = "cpu") {
        v.push(BackendKind::Cpu);
    }
    v
}

/// The (inference) device of `kind`, checked by running one small operation on it.
/// Training uses `device.clone().autodiff()`.
pub fn open_device(kind: BackendKind) -> Result<Device> {
    let err = |message: String| TrainError::Backend {
        backend: kind.name().into(),
        message,
    };
    let device = match kind {
        BackendKind::Flex => Device::flex(),
        #[allow(deprecated)] // ndarray is deprecated in favour of flex; users asked for it.
        BackendKind::Ndarray => Device::ndarray(),
        BackendKind::Wgpu => wgpu_device().map_err(err)?,
        BackendKind::Cuda => cuda_device().map_err(err)?,
        BackendKind::Cpu => cpu_device().map_err(err)?,
    };
    // Backends open their device lazily and panic when there is none: find out here.
    let probe = device.clone();
    std::panic::catch_unwind(move || {
        let x = Tensor::<1>::from_floats([1.0, 2.0], &probe);
        let s: f32 = x.sum().into_scalar();
        s
    })
    .map_err(|panic| {
        let what = panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "the backend panicked".into());
        err(format!("no usable device: {what}"))
    })
    .and_then(|s| {
        if s == 3.0 {
            Ok(device)
        } else {
            Err(err(format!("device self-test computed 1 + 2 = {s}")))
        }
    })
}

#[cfg(feature = "wgpu")]
fn wgpu_device() -> std::result::Result<Device, String> {
    Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_device() -> std::result::Result<Device, String> {
    Err("not compiled into this binary (build with `--features wgpu`)".into())
}

#[cfg(feature = "cuda")]
fn cuda_device() -> std::result::Result<Device, String> {
    Ok(Device::cuda(0))
}

#[cfg(not(feature = "cuda"))]
fn cuda_device() -> std::result::Result<Device, String> {
    Err("not compiled into this binary (build with `--features cuda`)".into())
}

#[cfg(feature = "cpu")]
fn cpu_device() -> std::result::Result<Device, String> {
    Ok(Device::cpu())
}

#[cfg(not(feature = "cpu"))]
fn cpu_device() -> std::result::Result<Device, String> {
    Err("not compiled into this binary (build with `--features cpu`)".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_backend_parses_and_without_its_feature_is_a_clear_error() {
        assert_eq!(BackendKind::parse("cpu").unwrap(), BackendKind::Cpu);
        assert_eq!(BackendKind::Cpu.name(), "cpu");
        if cfg!(feature = "cpu") {
            assert!(compiled_backends().contains(&BackendKind::Cpu));
        } else {
            assert!(!compiled_backends().contains(&BackendKind::Cpu));
            let message = open_device(BackendKind::Cpu).unwrap_err().to_string();
            assert!(
                message.contains("cpu") && message.contains("--features cpu"),
                "{message}"
            );
        }
    }
}
