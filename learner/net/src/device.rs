//! Device selection for the learner and for actor inference.

use tch::Device;

/// Parses `auto`, `cpu`, `cuda` or `cuda:N`. `auto` is the first CUDA device when libtorch sees
/// one (the CUDA libraries are only installed by `TAP_CUDA=1 scripts/setup.sh`), else the CPU.
pub fn parse_device(s: &str) -> Result<Device, String> {
    match s {
        "auto" => Ok(Device::cuda_if_available()),
        "cpu" => Ok(Device::Cpu),
        "cuda" => cuda(0),
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(i)) => cuda(i),
            _ => Err(format!(
                "device `{other}`: expected auto, cpu, cuda or cuda:N"
            )),
        },
    }
}

fn cuda(i: usize) -> Result<Device, String> {
    let n = tch::Cuda::device_count() as usize;
    if i < n {
        Ok(Device::Cuda(i))
    } else {
        Err(format!(
            "device cuda:{i} requested but libtorch sees {n} CUDA device(s); \
             install the CUDA build with `TAP_CUDA=1 scripts/setup.sh`"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, Tensor};

    #[test]
    fn cpu_works_and_bad_names_are_refused() {
        assert_eq!(parse_device("cpu"), Ok(Device::Cpu));
        let d = parse_device("auto").unwrap();
        // libtorch is linked and computes: (1 + 2 + 3) * 2.
        let t = Tensor::from_slice(&[1f32, 2.0, 3.0]).to_device(d) * 2;
        assert_eq!(t.sum(Kind::Float).double_value(&[]), 12.0);
        assert!(parse_device("gpu").unwrap_err().contains("expected"));
        assert!(parse_device("cuda:x").is_err());
        if tch::Cuda::device_count() == 0 {
            assert!(parse_device("cuda").unwrap_err().contains("TAP_CUDA=1"));
        }
    }
}
