//! The ensemble evaluator: all K members of a network in one pass.
//!
//! Layer 1 of all members is one `[K*n_1, n_0] x [n_0, T]` product (T = 1 for a step), the
//! hidden activation of the last hidden layer is fused into the output layer's row-wise dot,
//! and every buffer is allocated once per posterior shape. Parallelism is explicit:
//! `Par::Seq`, one thread, so a step's cost does not depend on a global pool.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::error::{Result, TwinError};
use crate::posterior::{NetWeights, Posterior};
use crate::scalar::Real;
use crate::spec::{Activation, NetworkSpec};

#[inline(always)]
fn act<T: Real>(a: Activation, v: T) -> T {
    match a {
        Activation::Relu => {
            if v > T::zero_() {
                v
            } else {
                T::zero_()
            }
        }
        Activation::Tanh => v.tanh(),
    }
}

/// Dot product of `w` and `act(h)`, eight lanes wide so that the compiler vectorises it
/// without reassociating a single accumulator.
// Lane-indexed loops over fixed [T; 8] arrays are what the vectoriser wants here.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn act_dot<T: Real>(a: Activation, w: &[T], h: &[T]) -> T {
    let mut acc = [T::zero_(); 8];
    let wc = w.chunks_exact(8);
    let hc = h.chunks_exact(8);
    let (wr, hr) = (wc.remainder(), hc.remainder());
    match a {
        Activation::Relu => {
            for (wc, hc) in wc.zip(hc) {
                for i in 0..8 {
                    let v = if hc[i] > T::zero_() {
                        hc[i]
                    } else {
                        T::zero_()
                    };
                    acc[i] += wc[i] * v;
                }
            }
        }
        Activation::Tanh => {
            for (wc, hc) in wc.zip(hc) {
                for i in 0..8 {
                    acc[i] += wc[i] * hc[i].tanh();
                }
            }
        }
    }
    let mut s = T::zero_();
    for (w, h) in wr.iter().zip(hr) {
        s += *w * act(a, *h);
    }
    for v in acc {
        s += v;
    }
    s
}

#[inline(always)]
fn plain_dot<T: Real>(w: &[T], x: &[T]) -> T {
    let mut s = T::zero_();
    for (w, x) in w.iter().zip(x) {
        s += *w * *x;
    }
    s
}

/// Scratch sizes of [`forward`] for `kb` members and `tb` time steps.
pub(crate) fn scratch_lens<T>(net: &NetWeights<T>, kb: usize, tb: usize) -> Vec<usize> {
    let nl = net.layers.len();
    net.layers[..nl - 1]
        .iter()
        .map(|l| kb * l.n_out * tb)
        .collect()
}

/// Evaluate members `m0..m0+kb` of `net` (K = `k_total`) on `tb` scaled input columns `x`
/// (column-major `[n_0, tb]`), writing the raw (scaled) outputs to `out[t*kb + i]`.
/// `bufs[l]` holds hidden layer l, column-major `[kb*n_l, tb]`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward<T: Real>(
    net: &NetWeights<T>,
    a: Activation,
    k_total: usize,
    m0: usize,
    kb: usize,
    x: &[T],
    tb: usize,
    bufs: &mut [Vec<T>],
    out: &mut [T],
) {
    let nl = net.layers.len();
    let n0 = net.layers[0].n_in;
    if nl == 1 {
        // A linear model: the output layer sees the regressors directly.
        let l = &net.layers[0];
        for t in 0..tb {
            let xt = &x[t * n0..(t + 1) * n0];
            for i in 0..kb {
                let m = m0 + i;
                out[t * kb + i] = l.b[m] + plain_dot(&l.w[m * n0..(m + 1) * n0], xt);
            }
        }
        return;
    }
    if kb == 1 && tb == 1 {
        return forward_member(net, a, k_total, m0, x, bufs, out);
    }
    // Layer 1, all kb members at once: bias broadcast into dst, then dst += W1 x.
    {
        let l = &net.layers[0];
        let rows = kb * l.n_out;
        let dst = &mut bufs[0][..rows * tb];
        let bias = &l.b[m0 * l.n_out..m0 * l.n_out + rows];
        for t in 0..tb {
            dst[t * rows..(t + 1) * rows].copy_from_slice(bias);
        }
        let col_stride = k_total * l.n_out;
        let lhs =
            MatRef::from_column_major_slice_with_stride(&l.w[m0 * l.n_out..], rows, n0, col_stride);
        let rhs = MatRef::from_column_major_slice(&x[..n0 * tb], n0, tb);
        let dstm = MatMut::from_column_major_slice_mut(dst, rows, tb);
        matmul(dstm, Accum::Add, lhs, rhs, T::one_(), Par::Seq);
    }
    // Deeper hidden layers: each member its own small product.
    for li in 1..nl - 1 {
        let l = &net.layers[li];
        let (n_in, n_out) = (l.n_in, l.n_out);
        // The previous layer's activation is applied here, in place; the last hidden layer's
        // is fused into the output dot below.
        let (prev, rest) = bufs.split_at_mut(li);
        let prev = &mut prev[li - 1][..kb * n_in * tb];
        for v in prev.iter_mut() {
            *v = act(a, *v);
        }
        let cur = &mut rest[0][..kb * n_out * tb];
        for t in 0..tb {
            for i in 0..kb {
                let s = t * kb * n_out + i * n_out;
                cur[s..s + n_out].copy_from_slice(&l.b[(m0 + i) * n_out..(m0 + i + 1) * n_out]);
            }
        }
        if tb == 1 {
            // One time step (the twin's step): each member's product is a matrix-vector
            // product of a few thousand multiply-adds, for which a matrix product's set-up per
            // call costs as much as the work; plain axpy loops over contiguous columns.
            for i in 0..kb {
                let w = &l.w[(m0 + i) * n_out * n_in..(m0 + i + 1) * n_out * n_in];
                let (pi, ci) = (&prev[i * n_in..(i + 1) * n_in], i * n_out);
                let c = &mut cur[ci..ci + n_out];
                for (col, &pc) in pi.iter().enumerate() {
                    for (cv, &wv) in c.iter_mut().zip(&w[col * n_out..(col + 1) * n_out]) {
                        *cv += wv * pc;
                    }
                }
            }
            continue;
        }
        for i in 0..kb {
            let m = m0 + i;
            let lhs = MatRef::from_column_major_slice(
                &l.w[m * n_out * n_in..(m + 1) * n_out * n_in],
                n_out,
                n_in,
            );
            let rhs =
                MatRef::from_column_major_slice_with_stride(&prev[i * n_in..], n_in, tb, kb * n_in);
            let dstm = MatMut::from_column_major_slice_with_stride_mut(
                &mut cur[i * n_out..],
                n_out,
                tb,
                kb * n_out,
            );
            matmul(dstm, Accum::Add, lhs, rhs, T::one_(), Par::Seq);
        }
    }
    // Output layer: row-wise dot with the activation of the last hidden layer fused in.
    let l = &net.layers[nl - 1];
    let n_in = l.n_in;
    let h = &bufs[nl - 2];
    for t in 0..tb {
        let ht = &h[t * kb * n_in..(t + 1) * kb * n_in];
        for i in 0..kb {
            let m = m0 + i;
            out[t * kb + i] = l.b[m]
                + act_dot(
                    a,
                    &l.w[m * n_in..(m + 1) * n_in],
                    &ht[i * n_in..(i + 1) * n_in],
                );
        }
    }
}

/// [`forward`] for one member on one input column, as plain loops: a free run evaluates
/// members one by one on their own trajectories (100 members x 60 steps x 6 networks per
/// forecast), where a general matrix product's set-up per call cost more than its work (it
/// was most of the twin's time per sample). Every update is an axpy over a contiguous
/// column, which the compiler vectorises.
fn forward_member<T: Real>(
    net: &NetWeights<T>,
    a: Activation,
    k_total: usize,
    m: usize,
    x: &[T],
    bufs: &mut [Vec<T>],
    out: &mut [T],
) {
    let nl = net.layers.len();
    let l = &net.layers[0];
    let n1 = l.n_out;
    let h = &mut bufs[0][..n1];
    h.copy_from_slice(&l.b[m * n1..(m + 1) * n1]);
    for (c, &xc) in x[..l.n_in].iter().enumerate() {
        let col = &l.w[c * k_total * n1 + m * n1..c * k_total * n1 + (m + 1) * n1];
        for (hv, &w) in h.iter_mut().zip(col) {
            *hv += w * xc;
        }
    }
    for li in 1..nl - 1 {
        let l = &net.layers[li];
        let (n_in, n_out) = (l.n_in, l.n_out);
        let (prev, rest) = bufs.split_at_mut(li);
        let prev = &mut prev[li - 1][..n_in];
        for v in prev.iter_mut() {
            *v = act(a, *v);
        }
        let cur = &mut rest[0][..n_out];
        cur.copy_from_slice(&l.b[m * n_out..(m + 1) * n_out]);
        let w = &l.w[m * n_out * n_in..(m + 1) * n_out * n_in];
        for (c, &pc) in prev.iter().enumerate() {
            for (cv, &wv) in cur.iter_mut().zip(&w[c * n_out..(c + 1) * n_out]) {
                *cv += wv * pc;
            }
        }
    }
    let l = &net.layers[nl - 1];
    let n_in = l.n_in;
    out[0] = l.b[m] + act_dot(a, &l.w[m * n_in..(m + 1) * n_in], &bufs[nl - 2][..n_in]);
}

/// Scale raw regressors into `dst`, checking their number and finiteness.
pub(crate) fn scale_into<T: Real>(spec: &NetworkSpec, raw: &[f64], dst: &mut [T]) -> Result<()> {
    let n = spec.n_inputs();
    if raw.len() != n {
        return Err(TwinError::Argument {
            name: format!("regressors of {}", spec.name),
            problem: format!("{} values, the spec needs {n}", raw.len()),
        });
    }
    for (j, ((d, &x), (&mu, &sd))) in dst
        .iter_mut()
        .zip(raw)
        .zip(spec.x_mean.iter().zip(&spec.x_std))
        .enumerate()
    {
        if !x.is_finite() {
            return Err(TwinError::Argument {
                name: format!("regressors of {}", spec.name),
                problem: format!("column {j} is {x}"),
            });
        }
        *d = T::from_f64((x - mu) / sd);
    }
    Ok(())
}

/// Per-step evaluator with buffers sized for one posterior shape.
#[derive(Debug)]
pub struct Evaluator<T> {
    /// (K, widths of every network): buffers are reallocated only when this changes.
    shape: (usize, Vec<Vec<usize>>),
    xs: Vec<Vec<T>>,
    bufs: Vec<Vec<Vec<T>>>,
    raw: Vec<Vec<T>>,
    /// Per network, the K members' predictions in the target's physical unit.
    preds: Vec<Vec<f64>>,
}

fn shape_of<T>(p: &Posterior<T>) -> (usize, Vec<Vec<usize>>) {
    (p.k, p.spec.networks.iter().map(|n| n.widths()).collect())
}

impl<T: Real> Evaluator<T> {
    pub fn new(p: &Posterior<T>) -> Self {
        let mut e = Self {
            shape: (0, Vec::new()),
            xs: Vec::new(),
            bufs: Vec::new(),
            raw: Vec::new(),
            preds: Vec::new(),
        };
        e.ensure(p);
        e
    }

    /// Reallocate the buffers if `p` has another shape than the last one (a swap).
    pub fn ensure(&mut self, p: &Posterior<T>) {
        let shape = shape_of(p);
        if shape == self.shape {
            return;
        }
        self.xs = p
            .spec
            .networks
            .iter()
            .map(|n| vec![T::zero_(); n.n_inputs()])
            .collect();
        self.bufs = p
            .nets
            .iter()
            .map(|n| {
                scratch_lens(n, p.k, 1)
                    .into_iter()
                    .map(|len| vec![T::zero_(); len])
                    .collect()
            })
            .collect();
        self.raw = p.nets.iter().map(|_| vec![T::zero_(); p.k]).collect();
        self.preds = p.nets.iter().map(|_| vec![0.0; p.k]).collect();
        self.shape = shape;
    }

    /// One step of every network: `regressors[n]` are network n's raw regressors (column
    /// order of the spec). Returns, per network, the K predictions in physical units.
    pub fn step(&mut self, p: &Posterior<T>, regressors: &[Vec<f64>]) -> Result<&[Vec<f64>]> {
        self.ensure(p);
        if regressors.len() != p.nets.len() {
            return Err(TwinError::Argument {
                name: "regressors".into(),
                problem: format!(
                    "{} networks given, the posterior has {}",
                    regressors.len(),
                    p.nets.len()
                ),
            });
        }
        for (ni, spec) in p.spec.networks.iter().enumerate() {
            scale_into(spec, &regressors[ni], &mut self.xs[ni])?;
            forward(
                &p.nets[ni],
                spec.activation,
                p.k,
                0,
                p.k,
                &self.xs[ni],
                1,
                &mut self.bufs[ni],
                &mut self.raw[ni],
            );
            for (dst, r) in self.preds[ni].iter_mut().zip(&self.raw[ni]) {
                *dst = spec.y_mean + spec.y_std * r.to_f64();
            }
        }
        Ok(&self.preds)
    }

    /// The predictions of the last step.
    pub fn preds(&self) -> &[Vec<f64>] {
        &self.preds
    }
}

/// Time-step tile of the batched path: wide enough for a matrix-matrix product, small enough
/// that a member block's hidden activations stay in cache.
const BATCH_TILE: usize = 32;

/// Batched evaluation of network `net` over many time steps for replay and backtests:
/// `rows` is row-major `[n_steps, n_0]` raw regressors; the result is row-major
/// `[n_steps, K]` predictions in physical units.
pub fn predict_batch<T: Real>(p: &Posterior<T>, net: usize, rows: &[f64]) -> Result<Vec<f64>> {
    let spec = p
        .spec
        .networks
        .get(net)
        .ok_or_else(|| TwinError::Argument {
            name: "net".into(),
            problem: format!("index {net}, the posterior has {} networks", p.nets.len()),
        })?;
    let n0 = spec.n_inputs();
    if !rows.len().is_multiple_of(n0) {
        return Err(TwinError::Argument {
            name: "rows".into(),
            problem: format!("length {} is not a multiple of {n0} regressors", rows.len()),
        });
    }
    let n_steps = rows.len() / n0;
    let weights = &p.nets[net];
    let widest = weights.layers.iter().map(|l| l.n_out).max().unwrap_or(1);
    // Members per block so that one block's hidden tile is about 256 KiB.
    let kb_max = ((256 * 1024) / (std::mem::size_of::<T>() * widest * BATCH_TILE)).clamp(1, p.k);
    let mut bufs: Vec<Vec<T>> = scratch_lens(weights, kb_max, BATCH_TILE)
        .into_iter()
        .map(|len| vec![T::zero_(); len])
        .collect();
    let mut x = vec![T::zero_(); n0 * BATCH_TILE];
    let mut raw = vec![T::zero_(); kb_max * BATCH_TILE];
    let mut result = vec![0.0; n_steps * p.k];
    for t0 in (0..n_steps).step_by(BATCH_TILE) {
        let tb = BATCH_TILE.min(n_steps - t0);
        for t in 0..tb {
            scale_into(
                spec,
                &rows[(t0 + t) * n0..(t0 + t + 1) * n0],
                &mut x[t * n0..(t + 1) * n0],
            )?;
        }
        for m0 in (0..p.k).step_by(kb_max) {
            let kb = kb_max.min(p.k - m0);
            forward(
                weights,
                spec.activation,
                p.k,
                m0,
                kb,
                &x,
                tb,
                &mut bufs,
                &mut raw,
            );
            for t in 0..tb {
                let dst = &mut result[(t0 + t) * p.k + m0..(t0 + t) * p.k + m0 + kb];
                for (d, r) in dst.iter_mut().zip(&raw[t * kb..(t + 1) * kb]) {
                    *d = spec.y_mean + spec.y_std * r.to_f64();
                }
            }
        }
    }
    Ok(result)
}

/// Single-member evaluation with caller-held scratch (free-run rolls members one by one,
/// each on its own regressors).
#[derive(Debug)]
pub(crate) struct MemberScratch<T> {
    x: Vec<T>,
    bufs: Vec<Vec<T>>,
    out: [T; 1],
}

impl<T: Real> MemberScratch<T> {
    pub(crate) fn new(p: &Posterior<T>, net: usize) -> Self {
        Self {
            x: vec![T::zero_(); p.spec.networks[net].n_inputs()],
            bufs: scratch_lens(&p.nets[net], 1, 1)
                .into_iter()
                .map(|len| vec![T::zero_(); len])
                .collect(),
            out: [T::zero_()],
        }
    }

    /// Member `m` of network `net` on raw regressors, in physical units.
    pub(crate) fn eval(
        &mut self,
        p: &Posterior<T>,
        net: usize,
        m: usize,
        raw: &[f64],
    ) -> Result<f64> {
        let spec = &p.spec.networks[net];
        scale_into(spec, raw, &mut self.x)?;
        forward(
            &p.nets[net],
            spec.activation,
            p.k,
            m,
            1,
            &self.x,
            1,
            &mut self.bufs,
            &mut self.out,
        );
        Ok(spec.y_mean + spec.y_std * self.out[0].to_f64())
    }
}
