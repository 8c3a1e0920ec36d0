//! The posterior store: a safetensors file (docs/CONTRACTS.md) read into stacked weights.
//!
//! Layer 1 of every network is kept as one column-major `[K*n_1, n_0]` matrix so that a step
//! evaluates all K members with a single matrix-vector product that streams the weights once.
//! Deeper hidden layers (if any) are per member `[n_l, n_{l-1}]` column-major blocks, the
//! output layer a row-major `[K, n_{L-1}]` matrix for a row-wise dot.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use crate::error::{Result, TwinError};
use crate::scalar::Real;
use crate::spec::{FORMAT_NAME, NetworkSpec, SPEC_SCHEMA_VERSION, Spec};

/// One dense layer of all K members.
#[derive(Debug, Clone)]
pub struct Layer<T> {
    /// Output width n_l.
    pub n_out: usize,
    /// Input width n_{l-1}.
    pub n_in: usize,
    /// Layer 1: column-major `[K*n_out, n_in]` (row `k*n_out + h`). Deeper hidden layers:
    /// K consecutive column-major `[n_out, n_in]` blocks. Output layer (n_out = 1): row-major
    /// `[K, n_in]`.
    pub w: Vec<T>,
    /// `[K*n_out]`, member-major.
    pub b: Vec<T>,
}

/// One network's K samples.
#[derive(Debug, Clone)]
pub struct NetWeights<T> {
    pub layers: Vec<Layer<T>>,
}

/// A validated posterior: the spec and the stacked weights of every network.
#[derive(Debug, Clone)]
pub struct Posterior<T> {
    pub spec: Spec,
    /// Number of ensemble members.
    pub k: usize,
    pub nets: Vec<NetWeights<T>>,
    /// dtype of the file it came from, for status messages.
    pub file_dtype: String,
}

fn dtype_name(d: Dtype) -> String {
    format!("{d:?}")
}

/// Read tensor `name` as f64 values in row-major order, checking the shape (any of `accepted`)
/// and finiteness.
fn read_tensor(
    st: &SafeTensors<'_>,
    name: &str,
    accepted: &[Vec<usize>],
    file_dtype: &mut Option<Dtype>,
) -> Result<Vec<f64>> {
    let view = st.tensor(name).map_err(|_| TwinError::MissingTensor {
        tensor: name.to_string(),
        expected: accepted[0].clone(),
    })?;
    let dt = view.dtype();
    if !matches!(dt, Dtype::F32 | Dtype::F64) {
        return Err(TwinError::Dtype {
            tensor: name.into(),
            expected: "F32 or F64".into(),
            found: dtype_name(dt),
        });
    }
    match file_dtype {
        Some(d) if *d != dt => {
            return Err(TwinError::Dtype {
                tensor: name.into(),
                expected: dtype_name(*d),
                found: dtype_name(dt),
            });
        }
        _ => *file_dtype = Some(dt),
    }
    if !accepted.iter().any(|s| s.as_slice() == view.shape()) {
        return Err(TwinError::Shape {
            tensor: name.into(),
            expected: accepted[0].clone(),
            found: view.shape().to_vec(),
        });
    }
    let data = view.data();
    let values: Vec<f64> = match dt {
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
            .collect(),
        _ => data
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect(),
    };
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(TwinError::NonFinite {
            tensor: name.into(),
            index,
            value: values[index],
        });
    }
    Ok(values)
}

impl<T: Real> Posterior<T> {
    /// Read a posterior file from disk.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| TwinError::Io {
            path: path.display().to_string(),
            problem: e.to_string(),
        })?;
        Self::from_bytes(&bytes)
    }

    /// Parse and validate safetensors bytes: metadata, spec, every tensor's presence, shape,
    /// dtype and finiteness, and no tensor the spec does not name.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (_, meta) =
            SafeTensors::read_metadata(bytes).map_err(|e| TwinError::Format(e.to_string()))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| TwinError::Format(e.to_string()))?;
        let empty = HashMap::new();
        let md = meta.metadata().as_ref().unwrap_or(&empty);
        let get = |key: &str| {
            md.get(key).ok_or_else(|| TwinError::Metadata {
                key: key.into(),
                problem: "missing from __metadata__".into(),
            })
        };
        let format = get("format")?;
        if format != FORMAT_NAME {
            return Err(TwinError::Metadata {
                key: "format".into(),
                problem: format!("is {format:?}, expected {FORMAT_NAME:?}"),
            });
        }
        let sv = get("schema_version")?;
        if sv.trim() != SPEC_SCHEMA_VERSION.to_string() {
            return Err(TwinError::Metadata {
                key: "schema_version".into(),
                problem: format!("is {sv:?}, this twin reads {SPEC_SCHEMA_VERSION}"),
            });
        }
        let spec = Spec::from_json(get("spec")?)?;

        let mut file_dtype = None;
        let mut k: Option<usize> = None;
        let mut known = HashSet::new();
        let mut nets = Vec::with_capacity(spec.networks.len());
        for net in &spec.networks {
            nets.push(Self::read_net(
                &st,
                net,
                &mut k,
                &mut file_dtype,
                &mut known,
            )?);
        }
        if let Some(extra) = st.names().into_iter().find(|n| !known.contains(*n)) {
            return Err(TwinError::UnexpectedTensor {
                tensor: extra.to_string(),
            });
        }
        Ok(Self {
            spec,
            k: k.unwrap_or(0),
            nets,
            file_dtype: file_dtype.map(dtype_name).unwrap_or_default(),
        })
    }

    fn read_net(
        st: &SafeTensors<'_>,
        net: &NetworkSpec,
        k: &mut Option<usize>,
        file_dtype: &mut Option<Dtype>,
        known: &mut HashSet<String>,
    ) -> Result<NetWeights<T>> {
        let widths = net.widths();
        let n_layers = widths.len() - 1;
        // K comes from the first network's first weight tensor; every other tensor must agree.
        let kk = match *k {
            Some(kk) => kk,
            None => {
                let name = format!("{}.w1", net.name);
                let view = st.tensor(&name).map_err(|_| TwinError::MissingTensor {
                    tensor: name.clone(),
                    expected: vec![0, widths[1], widths[0]],
                })?;
                let kk = view.shape().first().copied().unwrap_or(0);
                if kk == 0 {
                    return Err(TwinError::Shape {
                        tensor: name,
                        expected: vec![1, widths[1], widths[0]],
                        found: view.shape().to_vec(),
                    });
                }
                *k = Some(kk);
                kk
            }
        };
        let mut layers = Vec::with_capacity(n_layers);
        for l in 1..=n_layers {
            let (n_in, n_out) = (widths[l - 1], widths[l]);
            let wname = format!("{}.w{l}", net.name);
            let bname = format!("{}.b{l}", net.name);
            known.insert(wname.clone());
            known.insert(bname.clone());
            let last = l == n_layers;
            let (wshapes, bshapes) = if last {
                (
                    vec![vec![kk, n_in], vec![kk, 1, n_in]],
                    vec![vec![kk], vec![kk, 1]],
                )
            } else {
                (vec![vec![kk, n_out, n_in]], vec![vec![kk, n_out]])
            };
            let w_rm = read_tensor(st, &wname, &wshapes, file_dtype)?;
            let b = read_tensor(st, &bname, &bshapes, file_dtype)?;
            let w: Vec<T> = if last {
                w_rm.iter().map(|&v| T::from_f64(v)).collect()
            } else if l == 1 {
                // [K, n_out, n_in] row-major is a row-major [K*n_out, n_in]; store it
                // column-major so that the step's product reads each column contiguously.
                let rows = kk * n_out;
                let mut w = vec![T::zero_(); rows * n_in];
                for r in 0..rows {
                    for c in 0..n_in {
                        w[c * rows + r] = T::from_f64(w_rm[r * n_in + c]);
                    }
                }
                w
            } else {
                let mut w = vec![T::zero_(); kk * n_out * n_in];
                for m in 0..kk {
                    let base = m * n_out * n_in;
                    for r in 0..n_out {
                        for c in 0..n_in {
                            w[base + c * n_out + r] = T::from_f64(w_rm[base + r * n_in + c]);
                        }
                    }
                }
                w
            };
            layers.push(Layer {
                n_out,
                n_in,
                w,
                b: b.iter().map(|&v| T::from_f64(v)).collect(),
            });
        }
        Ok(NetWeights { layers })
    }

    /// Index of the network named `name`.
    pub fn net_index(&self, name: &str) -> Option<usize> {
        self.spec.networks.iter().position(|n| n.name == name)
    }

    /// Bytes of weights and biases read by one step (the bandwidth-limit numerator).
    pub fn weight_bytes(&self) -> usize {
        self.nets
            .iter()
            .flat_map(|n| n.layers.iter())
            .map(|l| (l.w.len() + l.b.len()) * std::mem::size_of::<T>())
            .sum()
    }

    /// Weights of member `m` of network `net`, layer `l` (0-based), row-major `[n_out, n_in]`
    /// and bias, as f64: the layout of the file, for export and for tests.
    pub fn member_layer(&self, net: usize, l: usize, m: usize) -> (Vec<f64>, Vec<f64>) {
        let layers = &self.nets[net].layers;
        let layer = &layers[l];
        let (n_out, n_in) = (layer.n_out, layer.n_in);
        let mut w = vec![0.0; n_out * n_in];
        let last = l + 1 == layers.len();
        for r in 0..n_out {
            for c in 0..n_in {
                w[r * n_in + c] = if last {
                    layer.w[m * n_in + c]
                } else if l == 0 {
                    layer.w[c * self.k * n_out + m * n_out + r]
                } else {
                    layer.w[m * n_out * n_in + c * n_out + r]
                }
                .to_f64();
            }
        }
        let b = layer.b[m * n_out..(m + 1) * n_out]
            .iter()
            .map(|v| v.to_f64())
            .collect();
        (w, b)
    }

    /// A new posterior holding members `members` (in that order) of this one: model-space
    /// reduction and the "mean network" both build on this.
    pub fn select(&self, members: &[usize]) -> Result<Self> {
        if members.is_empty() {
            return Err(TwinError::Argument {
                name: "members".into(),
                problem: "is empty".into(),
            });
        }
        if let Some(&bad) = members.iter().find(|&&m| m >= self.k) {
            return Err(TwinError::Argument {
                name: "members".into(),
                problem: format!("index {bad} out of range for K = {}", self.k),
            });
        }
        let kn = members.len();
        let nets = self
            .nets
            .iter()
            .map(|net| {
                let nl = net.layers.len();
                let layers = net
                    .layers
                    .iter()
                    .enumerate()
                    .map(|(l, layer)| {
                        let (n_out, n_in) = (layer.n_out, layer.n_in);
                        let mut w = Vec::with_capacity(kn * n_out * n_in);
                        if l == 0 && nl > 1 {
                            let rows_old = self.k * n_out;
                            for c in 0..n_in {
                                for &m in members {
                                    let s = c * rows_old + m * n_out;
                                    w.extend_from_slice(&layer.w[s..s + n_out]);
                                }
                            }
                        } else {
                            // Output layer (row-major) and deeper blocks are member-major.
                            let blk = n_out * n_in;
                            for &m in members {
                                w.extend_from_slice(&layer.w[m * blk..(m + 1) * blk]);
                            }
                        }
                        let mut b = Vec::with_capacity(kn * n_out);
                        for &m in members {
                            b.extend_from_slice(&layer.b[m * n_out..(m + 1) * n_out]);
                        }
                        Layer { n_out, n_in, w, b }
                    })
                    .collect();
                NetWeights { layers }
            })
            .collect();
        Ok(Self {
            spec: self.spec.clone(),
            k: kn,
            nets,
            file_dtype: self.file_dtype.clone(),
        })
    }

    /// The posterior-mean network (K = 1): the element-wise mean of every weight over the
    /// ensemble, the paper's "traditional" single model.
    pub fn mean_network(&self) -> Self {
        let kk = self.k as f64;
        let nets = self
            .nets
            .iter()
            .map(|net| {
                let nl = net.layers.len();
                let layers = net
                    .layers
                    .iter()
                    .enumerate()
                    .map(|(l, layer)| {
                        let (n_out, n_in) = (layer.n_out, layer.n_in);
                        let mut w = vec![0.0f64; n_out * n_in];
                        if l == 0 && nl > 1 {
                            let rows_old = self.k * n_out;
                            for c in 0..n_in {
                                for m in 0..self.k {
                                    for r in 0..n_out {
                                        w[c * n_out + r] +=
                                            layer.w[c * rows_old + m * n_out + r].to_f64();
                                    }
                                }
                            }
                        } else {
                            let blk = n_out * n_in;
                            for m in 0..self.k {
                                for (acc, v) in w.iter_mut().zip(&layer.w[m * blk..(m + 1) * blk]) {
                                    *acc += v.to_f64();
                                }
                            }
                        }
                        let mut b = vec![0.0f64; n_out];
                        for m in 0..self.k {
                            for (acc, v) in b.iter_mut().zip(&layer.b[m * n_out..(m + 1) * n_out]) {
                                *acc += v.to_f64();
                            }
                        }
                        Layer {
                            n_out,
                            n_in,
                            w: w.iter().map(|v| T::from_f64(v / kk)).collect(),
                            b: b.iter().map(|v| T::from_f64(v / kk)).collect(),
                        }
                    })
                    .collect();
                NetWeights { layers }
            })
            .collect();
        Self {
            spec: self.spec.clone(),
            k: 1,
            nets,
            file_dtype: self.file_dtype.clone(),
        }
    }
}

/// Serialise a posterior back to safetensors bytes in the file layout (f64 tensors), with the
/// given spec. Used by tests, by reduction export and by generators of test posteriors.
pub fn to_safetensors<T: Real>(p: &Posterior<T>, spec: &Spec) -> Result<Vec<u8>> {
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (ni, net) in spec.networks.iter().enumerate() {
        let nl = p.nets[ni].layers.len();
        for l in 0..nl {
            let layer = &p.nets[ni].layers[l];
            let (n_out, n_in) = (layer.n_out, layer.n_in);
            let mut w = Vec::with_capacity(p.k * n_out * n_in * 8);
            let mut b = Vec::with_capacity(p.k * n_out * 8);
            for m in 0..p.k {
                let (wm, bm) = p.member_layer(ni, l, m);
                w.extend(wm.iter().flat_map(|v| v.to_le_bytes()));
                b.extend(bm.iter().flat_map(|v| v.to_le_bytes()));
            }
            let last = l + 1 == nl;
            let (ws, bs) = if last {
                (vec![p.k, n_in], vec![p.k])
            } else {
                (vec![p.k, n_out, n_in], vec![p.k, n_out])
            };
            tensors.push((format!("{}.w{}", net.name, l + 1), ws, w));
            tensors.push((format!("{}.b{}", net.name, l + 1), bs, b));
        }
    }
    let views = tensors
        .iter()
        .map(|(n, s, d)| {
            safetensors::tensor::TensorView::new(Dtype::F64, s.clone(), d)
                .map(|v| (n.clone(), v))
                .map_err(|e| TwinError::Format(e.to_string()))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut md = HashMap::new();
    md.insert("format".to_string(), FORMAT_NAME.to_string());
    md.insert(
        "schema_version".to_string(),
        SPEC_SCHEMA_VERSION.to_string(),
    );
    md.insert("spec".to_string(), spec.to_json());
    safetensors::serialize(views, Some(md)).map_err(|e| TwinError::Format(e.to_string()))
}
