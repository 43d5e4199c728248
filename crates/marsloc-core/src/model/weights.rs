//! Weight files (`model.safetensors`), both ways: [`parse_safetensors`]
//! reads every dtype marsloc writes into f32 [`Tensors`], and [`encode`]
//! writes f32, f16, bf16 or int8, so that a rover uplinks and stores a model a half or
//! a third of the f32 size (the shipped model: 3.34 MB, 1.70 MB, 1.11 MB).
//!
//! The int8 layout (readable from Python with `safetensors.numpy`): every
//! tensor of rank 2 or more whose name ends in `weight` (the convolutions
//! and dense layers) is stored as `I8` with one symmetric scale per output
//! channel, in an f32 tensor named `{name}.qscale`; the value is
//! `q * qscale[channel]`. The output channel is axis 0 of a convolution
//! weight (`[out, in / groups, kh, kw]`) and the last axis of a dense weight
//! (burn's `[in, out]`). Everything else (batch-norm statistics, biases, the
//! skew-centrosymmetric input kernels) stays f32: it is a few kilobytes and
//! batch-norm folding amplifies its rounding. Per-channel rather than
//! per-tensor scales because MobileNetV2's depthwise kernels differ by
//! orders of magnitude from channel to channel.
//!
//! Written here rather than taken from a crate because the layout is ours:
//! safetensors has an `I8` dtype but no convention for scales.

use crate::error::Error;
use std::collections::HashMap;
use std::fmt;
use std::path::Path;
use std::str::FromStr;

/// Named f32 tensors: shape and row-major values.
pub type Tensors = HashMap<String, (Vec<usize>, Vec<f32>)>;

/// Reads every tensor of a safetensors file as f32.
pub fn read_safetensors(path: &Path) -> crate::error::Result<Tensors> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_safetensors(&bytes).map_err(|reason| Error::Format {
        path: path.to_path_buf(),
        format: "safetensors",
        reason,
    })
}

/// Parses safetensors bytes (f32, f16, bf16, or int8 with per-channel
/// scales as [`encode`] writes them), every tensor returned as f32.
pub fn parse_safetensors(bytes: &[u8]) -> std::result::Result<Tensors, String> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let mut out = HashMap::new();
    let mut int8 = Vec::new();
    for (name, view) in st.tensors() {
        let data = view.data();
        let values: Vec<f32> = match view.dtype() {
            safetensors::Dtype::F32 => data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            safetensors::Dtype::F16 => data
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            safetensors::Dtype::BF16 => data
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            safetensors::Dtype::I8 => {
                let codes = data.iter().map(|&b| b as i8).collect();
                int8.push((name, view.shape().to_vec(), codes));
                continue;
            }
            other => {
                return Err(format!(
                    "tensor {name} is {other:?}; f32, f16, bf16 or int8 expected"
                ));
            }
        };
        out.insert(name, (view.shape().to_vec(), values));
    }
    dequantize_all(&mut out, int8)?;
    // A model with a NaN or infinite weight answers nonsense with full
    // confidence ("0.00 m, score 1.000"); no reader of a model accepts one.
    let mut names: Vec<&String> = out.keys().collect();
    names.sort();
    for name in names {
        let values = &out[name].1;
        if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
            let count = values.iter().filter(|v| !v.is_finite()).count();
            return Err(format!(
                "tensor {name} holds {count} non-finite value(s) (first: {bad}); the model is damaged \
                 (retrain, or resume from an earlier checkpoint)"
            ));
        }
    }
    Ok(out)
}

/// Whether a safetensors file stores any tensor as int8 (what makes the
/// engine run int8 arithmetic); false for bytes that do not parse.
pub fn holds_int8(bytes: &[u8]) -> bool {
    safetensors::SafeTensors::deserialize(bytes).is_ok_and(|st| {
        st.tensors()
            .iter()
            .any(|(_, v)| v.dtype() == safetensors::Dtype::I8)
    })
}

/// Suffix of the tensor that holds an int8 tensor's per-channel scales.
pub const QSCALE_SUFFIX: &str = ".qscale";

/// How the weights of a model file are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightFormat {
    /// 32-bit floats, as training writes them.
    F32,
    /// IEEE half precision (half the size; about 3 significant digits).
    F16,
    /// bfloat16 (half the size; f32's range, about 2 significant digits).
    Bf16,
    /// Symmetric int8 with per-output-channel f32 scales (about a third of
    /// the size: batch norm and biases stay f32).
    Int8,
}

impl FromStr for WeightFormat {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "f32" => Ok(Self::F32),
            "f16" => Ok(Self::F16),
            "bf16" => Ok(Self::Bf16),
            "int8" | "i8" => Ok(Self::Int8),
            _ => Err(format!(
                "weight format \"{s}\" is not one of f32, f16, bf16, int8"
            )),
        }
    }
}

impl fmt::Display for WeightFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
            Self::Bf16 => "bf16",
            Self::Int8 => "int8",
        })
    }
}

/// The output-channel axis of a tensor int8 quantizes, or `None` for a
/// tensor that stays f32.
pub fn quant_axis(name: &str, shape: &[usize]) -> Option<usize> {
    if !name.ends_with("weight") || shape.len() < 2 {
        return None;
    }
    Some(if shape.len() == 2 { 1 } else { 0 })
}

/// Per-channel symmetric int8 of `values` (row-major, `shape`) along `axis`:
/// the codes and one scale per channel (an all-zero channel gets scale 1).
pub fn quantize(values: &[f32], shape: &[usize], axis: usize) -> (Vec<i8>, Vec<f32>) {
    let channels = shape[axis];
    let inner: usize = shape[axis + 1..].iter().product();
    let channel_of = |i: usize| (i / inner) % channels;
    let mut max = vec![0f32; channels];
    for (i, v) in values.iter().enumerate() {
        let c = channel_of(i);
        max[c] = max[c].max(v.abs());
    }
    let scales: Vec<f32> = max
        .iter()
        .map(|&m| if m > 0.0 { m / 127.0 } else { 1.0 })
        .collect();
    let codes = values
        .iter()
        .enumerate()
        .map(|(i, &v)| (v / scales[channel_of(i)]).round().clamp(-127.0, 127.0) as i8)
        .collect();
    (codes, scales)
}

/// The values int8 codes stand for (the inverse of [`quantize`] up to rounding).
pub fn dequantize(codes: &[i8], scales: &[f32], shape: &[usize], axis: usize) -> Vec<f32> {
    let channels = shape[axis];
    let inner: usize = shape[axis + 1..].iter().product();
    codes
        .iter()
        .enumerate()
        .map(|(i, &q)| q as f32 * scales[(i / inner) % channels])
        .collect()
}

/// Serializes f32 tensors as a safetensors file in `format`, names sorted
/// so that the same model always gives the same bytes.
pub fn encode(tensors: &Tensors, format: WeightFormat) -> Result<Vec<u8>, String> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let mut owned: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for name in names {
        let (shape, values) = &tensors[name];
        if shape.iter().product::<usize>() != values.len() {
            return Err(format!(
                "tensor {name}: shape {shape:?} does not hold {} values",
                values.len()
            ));
        }
        let f32_bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        match (format, quant_axis(name, shape)) {
            (WeightFormat::F32, _) | (WeightFormat::Int8, None) => owned.push((
                name.clone(),
                safetensors::Dtype::F32,
                shape.clone(),
                f32_bytes(values),
            )),
            (WeightFormat::F16, _) => owned.push((
                name.clone(),
                safetensors::Dtype::F16,
                shape.clone(),
                half_bytes(values, |v| half::f16::from_f32(v).to_le_bytes()),
            )),
            (WeightFormat::Bf16, _) => owned.push((
                name.clone(),
                safetensors::Dtype::BF16,
                shape.clone(),
                half_bytes(values, |v| half::bf16::from_f32(v).to_le_bytes()),
            )),
            (WeightFormat::Int8, Some(axis)) => {
                let (codes, scales) = quantize(values, shape, axis);
                owned.push((
                    name.clone(),
                    safetensors::Dtype::I8,
                    shape.clone(),
                    codes.iter().map(|&q| q as u8).collect(),
                ));
                owned.push((
                    format!("{name}{QSCALE_SUFFIX}"),
                    safetensors::Dtype::F32,
                    vec![scales.len()],
                    f32_bytes(&scales),
                ));
            }
        }
    }
    let views = owned
        .iter()
        .map(|(name, dtype, shape, data)| {
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), data)
                .map(|v| (name.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    safetensors::serialize(views, None).map_err(|e| e.to_string())
}

/// Little-endian bytes of `values` narrowed to a 16-bit float by `narrow`.
fn half_bytes(values: &[f32], narrow: impl Fn(f32) -> [u8; 2]) -> Vec<u8> {
    values.iter().flat_map(|&v| narrow(v)).collect()
}

/// Replaces every int8 tensor of a parsed file by its f32 values, consuming
/// its `.qscale` tensor; `int8` holds the codes of the file's `I8` tensors.
/// Refuses a code tensor without scales, scales of the wrong length, and
/// scales without a code tensor.
pub fn dequantize_all(
    tensors: &mut Tensors,
    int8: Vec<(String, Vec<usize>, Vec<i8>)>,
) -> Result<(), String> {
    for (name, shape, codes) in int8 {
        let axis = quant_axis(&name, &shape).ok_or_else(|| {
            format!("tensor {name} is int8, but only weights of rank 2 or more may be")
        })?;
        let scale_name = format!("{name}{QSCALE_SUFFIX}");
        let (sshape, scales) = tensors
            .remove(&scale_name)
            .ok_or_else(|| format!("int8 tensor {name} has no {scale_name} scales"))?;
        if sshape != [shape[axis]] {
            return Err(format!(
                "{scale_name} is {sshape:?}, but {name} {shape:?} needs [{}] scales",
                shape[axis]
            ));
        }
        if let Some(bad) = scales.iter().find(|s| !s.is_finite()) {
            return Err(format!("{scale_name} holds a non-finite scale {bad}"));
        }
        let values = dequantize(&codes, &scales, &shape, axis);
        tensors.insert(name, (shape, values));
    }
    if let Some(orphan) = tensors.keys().find(|k| k.ends_with(QSCALE_SUFFIX)) {
        return Err(format!(
            "{orphan} scales an int8 tensor the file does not hold"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::parse_safetensors;
    use super::*;

    fn sample() -> Tensors {
        let mut t = Tensors::new();
        // Channel 1 is 100x smaller than channel 0: per-channel scales keep it.
        let conv: Vec<f32> = (0..2 * 3 * 3)
            .map(|i| {
                if i < 9 {
                    i as f32 - 4.0
                } else {
                    (i as f32 - 13.0) * 0.01
                }
            })
            .collect();
        t.insert("b.dw.conv.weight".into(), (vec![2, 1, 3, 3], conv));
        t.insert(
            "b.dense.weight".into(),
            (vec![3, 2], vec![1.0, -0.5, 0.25, 2.0, -1.0, 0.0]),
        );
        t.insert("b.bn.gamma".into(), (vec![2], vec![0.123_456_7, 2.0]));
        t
    }

    #[test]
    fn int8_round_trips_within_half_a_step_per_channel() {
        let t = sample();
        let bytes = encode(&t, WeightFormat::Int8).unwrap();
        let back = parse_safetensors(&bytes).unwrap();
        assert_eq!(back.len(), t.len(), "the .qscale tensors are consumed");
        for (name, (shape, values)) in &t {
            let (s, v) = &back[name];
            assert_eq!(s, shape);
            match quant_axis(name, shape) {
                None => assert_eq!(v, values, "{name} stays f32 exactly"),
                Some(axis) => {
                    let (_, scales) = quantize(values, shape, axis);
                    let inner: usize = shape[axis + 1..].iter().product();
                    for (i, (a, b)) in values.iter().zip(v).enumerate() {
                        let step = scales[(i / inner) % shape[axis]];
                        assert!(
                            (a - b).abs() <= 0.5 * step + 1e-7,
                            "{name}[{i}]: {a} vs {b}"
                        );
                    }
                }
            }
        }
        // The small channel keeps its resolution: its step is 0.04 / 127.
        let small = &back["b.dw.conv.weight"].1[9..];
        assert!((small[0] + 0.04).abs() < 1e-3, "{small:?}");
    }

    #[test]
    fn a_non_finite_weight_is_refused_in_every_format() {
        let mut t = sample();
        t.get_mut("b.bn.gamma").unwrap().1[1] = f32::NAN;
        for format in [WeightFormat::F32, WeightFormat::F16, WeightFormat::Bf16] {
            let bytes = encode(&t, format).unwrap();
            let e = parse_safetensors(&bytes).unwrap_err();
            assert!(
                e.contains("tensor b.bn.gamma holds 1 non-finite"),
                "{format:?}: {e}"
            );
        }
        t.get_mut("b.bn.gamma").unwrap().1[1] = f32::INFINITY;
        let e = parse_safetensors(&encode(&t, WeightFormat::F32).unwrap()).unwrap_err();
        assert!(e.contains("first: inf"), "{e}");
    }

    #[test]
    fn dense_weights_scale_along_the_output_axis() {
        let (_, scales) = quantize(&[1.0, -0.5, 0.25, 2.0, -1.0, 0.0], &[3, 2], 1);
        assert_eq!(scales, vec![1.0 / 127.0, 2.0 / 127.0]);
    }

    #[test]
    fn f16_and_bf16_halve_the_file_and_int8_quarters_it() {
        let mut t = Tensors::new();
        t.insert("w.weight".into(), (vec![64, 64], vec![0.5; 4096]));
        let f32_len = encode(&t, WeightFormat::F32).unwrap().len();
        // int8 pays 4 bytes of scale per output channel (64 here).
        for (fmt, lo, hi) in [
            (WeightFormat::F16, 1.95, 2.0),
            (WeightFormat::Bf16, 1.95, 2.0),
            (WeightFormat::Int8, 3.6, 4.0),
        ] {
            let len = encode(&t, fmt).unwrap().len() as f64;
            let ratio = f32_len as f64 / len;
            assert!((lo..=hi).contains(&ratio), "{fmt}: {f32_len} / {len}");
            assert_eq!(
                parse_safetensors(&encode(&t, fmt).unwrap()).unwrap()["w.weight"].1[7],
                0.5
            );
        }
    }

    #[test]
    fn broken_int8_files_are_refused() {
        let mut t = sample();
        let bytes = encode(&t, WeightFormat::Int8).unwrap();
        // Drop a scale tensor: rebuild the file without it.
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let kept: Vec<_> = st
            .tensors()
            .into_iter()
            .filter(|(n, _)| n != "b.dense.weight.qscale")
            .collect();
        let missing = safetensors::serialize(kept, None).unwrap();
        let err = parse_safetensors(&missing).unwrap_err();
        assert!(err.contains("no b.dense.weight.qscale"), "{err}");
        // An orphan scale.
        t.insert("x.qscale".into(), (vec![1], vec![1.0]));
        let err = parse_safetensors(&encode(&t, WeightFormat::F32).unwrap()).unwrap_err();
        assert!(err.contains("x.qscale"), "{err}");
        assert_eq!("INT8".parse::<WeightFormat>(), Ok(WeightFormat::Int8));
        assert!(
            "f64"
                .parse::<WeightFormat>()
                .unwrap_err()
                .contains("f32, f16, bf16, int8")
        );
    }
}
