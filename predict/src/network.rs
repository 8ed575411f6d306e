//! The paper's encoder–decoder (§III): Linear(8,10)+ReLU, Linear(10,6)+ReLU, an LSTM cell with
//! hidden size 6, then `L` heads of Linear(6,8)+ReLU, Linear(8,1)+ReLU reading the hidden state
//! at every step. Forward and backward are written by hand over a batch-contiguous layout:
//! every activation is stored as `[feature][lane]`, so the inner loops run over the lanes of a
//! chunk of trajectories and vectorise.
//!
//! Parameter shapes and the gate order (input, forget, cell, output) follow
//! `torch.nn.Linear` and `torch.nn.LSTMCell`, both biases of the LSTM included, so that
//! weights can be exchanged with PyTorch (see `predict/tests/fixtures/`).

use crate::real::{axpy, dot, Real};

pub const INPUT: usize = 8;
pub const HIDDEN1: usize = 10;
pub const HIDDEN2: usize = 6;
pub const STATE: usize = 6;
pub const GATES: usize = 4 * STATE;
pub const HEAD_HIDDEN: usize = 8;
const HEAD_SIZE: usize = HEAD_HIDDEN * STATE + HEAD_HIDDEN + HEAD_HIDDEN + 1;

/// Offsets of every tensor in the flat parameter vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    pub num_candidates: usize,
    pub w1: usize,
    pub b1: usize,
    pub w2: usize,
    pub b2: usize,
    pub w_ih: usize,
    pub b_ih: usize,
    pub w_hh: usize,
    pub b_hh: usize,
    pub heads: usize,
    pub total: usize,
}

/// Name, offset and shape `(rows, cols)` of a tensor, for checks and fixtures.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    pub name: String,
    pub offset: usize,
    pub rows: usize,
    pub cols: usize,
}

impl Layout {
    pub fn new(num_candidates: usize) -> Self {
        let w1 = 0;
        let b1 = w1 + HIDDEN1 * INPUT;
        let w2 = b1 + HIDDEN1;
        let b2 = w2 + HIDDEN2 * HIDDEN1;
        let w_ih = b2 + HIDDEN2;
        let b_ih = w_ih + GATES * HIDDEN2;
        let w_hh = b_ih + GATES;
        let b_hh = w_hh + GATES * STATE;
        let heads = b_hh + GATES;
        Self {
            num_candidates,
            w1,
            b1,
            w2,
            b2,
            w_ih,
            b_ih,
            w_hh,
            b_hh,
            heads,
            total: heads + num_candidates * HEAD_SIZE,
        }
    }

    /// Offsets of head `l`: (weight 1, bias 1, weight 2, bias 2).
    #[inline]
    pub fn head(&self, l: usize) -> (usize, usize, usize, usize) {
        let w = self.heads + l * HEAD_SIZE;
        let b = w + HEAD_HIDDEN * STATE;
        let w2 = b + HEAD_HIDDEN;
        (w, b, w2, w2 + HEAD_HIDDEN)
    }

    /// Every tensor in order, with PyTorch-style names.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let t = |name: String, offset, rows, cols| TensorSpec {
            name,
            offset,
            rows,
            cols,
        };
        let mut v = vec![
            t("enc1.weight".into(), self.w1, HIDDEN1, INPUT),
            t("enc1.bias".into(), self.b1, HIDDEN1, 1),
            t("enc2.weight".into(), self.w2, HIDDEN2, HIDDEN1),
            t("enc2.bias".into(), self.b2, HIDDEN2, 1),
            t("lstm.weight_ih".into(), self.w_ih, GATES, HIDDEN2),
            t("lstm.bias_ih".into(), self.b_ih, GATES, 1),
            t("lstm.weight_hh".into(), self.w_hh, GATES, STATE),
            t("lstm.bias_hh".into(), self.b_hh, GATES, 1),
        ];
        for l in 0..self.num_candidates {
            let (w, b, w2, b2) = self.head(l);
            v.push(t(format!("heads.{l}.0.weight"), w, HEAD_HIDDEN, STATE));
            v.push(t(format!("heads.{l}.0.bias"), b, HEAD_HIDDEN, 1));
            v.push(t(format!("heads.{l}.2.weight"), w2, 1, HEAD_HIDDEN));
            v.push(t(format!("heads.{l}.2.bias"), b2, 1, 1));
        }
        v
    }
}

/// Activations of one step for `lanes` lanes, all `[feature][lane]`.
#[derive(Clone, Debug, Default)]
pub struct StepBuffers<R> {
    pub z1: Vec<R>,
    pub z2: Vec<R>,
    /// Activated gates i, f, g, o.
    pub gates: Vec<R>,
    pub c: Vec<R>,
    pub tanh_c: Vec<R>,
    pub h: Vec<R>,
    pub z3: Vec<R>,
    /// Head outputs before the final ReLU.
    pub z4: Vec<R>,
}

impl<R: Real> StepBuffers<R> {
    pub fn new(lanes: usize, num_candidates: usize) -> Self {
        let z = |n: usize| vec![R::ZERO; n * lanes];
        Self {
            z1: z(HIDDEN1),
            z2: z(HIDDEN2),
            gates: z(GATES),
            c: z(STATE),
            tanh_c: z(STATE),
            h: z(STATE),
            z3: z(num_candidates * HEAD_HIDDEN),
            z4: z(num_candidates),
        }
    }
}

/// `out[o][..] = bias[o] + sum_i w[o][i] x[i][..]` over `lanes` lanes.
#[inline]
fn linear<R: Real>(w: &[R], bias: &[R], x: &[R], out: &mut [R], n_in: usize, lanes: usize) {
    for (o, row) in out.chunks_exact_mut(lanes).enumerate() {
        row.fill(bias[o]);
        for i in 0..n_in {
            axpy(row, w[o * n_in + i], &x[i * lanes..(i + 1) * lanes]);
        }
    }
}

/// One forward step for `lanes` lanes: normalised input `x` `[8][lanes]`, previous state
/// `h_prev`, `c_prev` `[6][lanes]`; writes every activation into `s`.
pub fn forward_step<R: Real>(
    p: &[R],
    lay: &Layout,
    lanes: usize,
    x: &[R],
    h_prev: &[R],
    c_prev: &[R],
    s: &mut StepBuffers<R>,
) {
    linear(&p[lay.w1..], &p[lay.b1..], x, &mut s.z1, INPUT, lanes);
    for v in s.z1.iter_mut() {
        *v = v.relu();
    }
    // s.z1 now holds relu(z1); the backward pass recovers the ReLU mask from it (a > 0 iff z > 0).
    linear(&p[lay.w2..], &p[lay.b2..], &s.z1, &mut s.z2, HIDDEN1, lanes);
    for v in s.z2.iter_mut() {
        *v = v.relu();
    }
    for (k, row) in s.gates.chunks_exact_mut(lanes).enumerate() {
        row.fill(p[lay.b_ih + k] + p[lay.b_hh + k]);
        for j in 0..HIDDEN2 {
            axpy(row, p[lay.w_ih + k * HIDDEN2 + j], &s.z2[j * lanes..(j + 1) * lanes]);
        }
        for j in 0..STATE {
            axpy(row, p[lay.w_hh + k * STATE + j], &h_prev[j * lanes..(j + 1) * lanes]);
        }
        let cell_gate = (2 * STATE..3 * STATE).contains(&k);
        for v in row.iter_mut() {
            *v = if cell_gate { v.tanh() } else { v.sigmoid() };
        }
    }
    let n = STATE * lanes;
    let (gi, rest) = s.gates.split_at(n);
    let (gf, rest) = rest.split_at(n);
    let (gg, go) = rest.split_at(n);
    for e in 0..n {
        let c = gf[e] * c_prev[e] + gi[e] * gg[e];
        s.c[e] = c;
        let tc = c.tanh();
        s.tanh_c[e] = tc;
        s.h[e] = go[e] * tc;
    }
    for l in 0..lay.num_candidates {
        let (w, b, w2, b2) = lay.head(l);
        let z3 = &mut s.z3[l * HEAD_HIDDEN * lanes..(l + 1) * HEAD_HIDDEN * lanes];
        linear(&p[w..], &p[b..], &s.h, z3, STATE, lanes);
        for v in z3.iter_mut() {
            *v = v.relu();
        }
        let z4 = &mut s.z4[l * lanes..(l + 1) * lanes];
        linear(&p[w2..], &p[b2..], z3, z4, HEAD_HIDDEN, lanes);
    }
}

/// A chunk of trajectories laid out for the network: `x` `[t][8][lanes]` (normalised), targets
/// and mask `[t][L][lanes]`.
#[derive(Clone, Debug, Default)]
pub struct Chunk<R> {
    pub lanes: usize,
    pub steps: usize,
    pub x: Vec<R>,
    pub target: Vec<R>,
    pub mask: Vec<R>,
}

/// Stored activations of a whole chunk for backpropagation through time, reused across calls.
#[derive(Clone, Debug, Default)]
pub struct Workspace<R> {
    steps: Vec<StepBuffers<R>>,
    lanes: usize,
    num_candidates: usize,
    dh: Vec<R>,
    dc: Vec<R>,
    dh_prev: Vec<R>,
    dgates: Vec<R>,
    da2: Vec<R>,
    da1: Vec<R>,
    dz3: Vec<R>,
    dy: Vec<R>,
    zeros: Vec<R>,
}

impl<R: Real> Workspace<R> {
    fn prepare(&mut self, steps: usize, lanes: usize, num_candidates: usize) {
        if self.lanes != lanes || self.num_candidates != num_candidates {
            self.steps.clear();
            self.lanes = lanes;
            self.num_candidates = num_candidates;
            let z = |n: usize| vec![R::ZERO; n * lanes];
            self.dh = z(STATE);
            self.dc = z(STATE);
            self.dh_prev = z(STATE);
            self.dgates = z(GATES);
            self.da2 = z(HIDDEN2);
            self.da1 = z(HIDDEN1);
            self.dz3 = z(HEAD_HIDDEN);
            self.dy = z(1);
            self.zeros = z(STATE);
        }
        while self.steps.len() < steps {
            self.steps.push(StepBuffers::new(lanes, num_candidates));
        }
    }

    /// Head outputs (before scaling) of step `t`, `[L][lanes]`, after [`forward_chunk`].
    pub fn outputs(&self, t: usize) -> &[R] {
        &self.steps[t].z4
    }
}

/// Forward over a whole chunk; returns the masked sum of squared errors.
pub fn forward_chunk<R: Real>(p: &[R], lay: &Layout, chunk: &Chunk<R>, ws: &mut Workspace<R>) -> R {
    let (lanes, l_count) = (chunk.lanes, lay.num_candidates);
    ws.prepare(chunk.steps, lanes, l_count);
    let mut sse = R::ZERO;
    for t in 0..chunk.steps {
        let (before, after) = ws.steps.split_at_mut(t);
        let (h_prev, c_prev) = match before.last() {
            Some(prev) => (&prev.h[..], &prev.c[..]),
            None => (&ws.zeros[..], &ws.zeros[..]),
        };
        let x = &chunk.x[t * INPUT * lanes..(t + 1) * INPUT * lanes];
        let s = &mut after[0];
        forward_step(p, lay, lanes, x, h_prev, c_prev, s);
        let base = t * l_count * lanes;
        for e in 0..l_count * lanes {
            let y = s.z4[e].relu();
            let d = y - chunk.target[base + e];
            sse += chunk.mask[base + e] * d * d;
        }
    }
    sse
}

/// Forward and backward over a chunk: adds `scale * d(SSE)/d(params)` to `grad` and returns the
/// SSE. With `scale = 1 / (number of unmasked targets in the batch)` the gradient is the one of
/// the batch's masked mean squared error.
pub fn forward_backward_chunk<R: Real>(
    p: &[R],
    lay: &Layout,
    chunk: &Chunk<R>,
    ws: &mut Workspace<R>,
    grad: &mut [R],
    scale: R,
) -> R {
    let sse = forward_chunk(p, lay, chunk, ws);
    let (lanes, l_count) = (chunk.lanes, lay.num_candidates);
    let two = R::from_f64(2.0);
    ws.dh.fill(R::ZERO);
    ws.dc.fill(R::ZERO);
    for t in (0..chunk.steps).rev() {
        let (before, after) = ws.steps.split_at(t);
        let s = &after[0];
        let (h_prev, c_prev) = match before.last() {
            Some(prev) => (&prev.h[..], &prev.c[..]),
            None => (&ws.zeros[..], &ws.zeros[..]),
        };
        let base = t * l_count * lanes;
        // Heads: dh (carried from t+1) gets the heads' contributions.
        for l in 0..l_count {
            let (w, b, w2, b2) = lay.head(l);
            let z4 = &s.z4[l * lanes..(l + 1) * lanes];
            let mut any = false;
            for e in 0..lanes {
                let m = chunk.mask[base + l * lanes + e];
                let d = if z4[e] > R::ZERO {
                    two * (z4[e] - chunk.target[base + l * lanes + e]) * m * scale
                } else {
                    R::ZERO
                };
                ws.dy[e] = d;
                any |= d != R::ZERO;
            }
            if !any {
                continue;
            }
            let a3 = &s.z3[l * HEAD_HIDDEN * lanes..(l + 1) * HEAD_HIDDEN * lanes];
            grad[b2] += crate::real::sum(&ws.dy);
            for m in 0..HEAD_HIDDEN {
                let a3m = &a3[m * lanes..(m + 1) * lanes];
                grad[w2 + m] += dot(&ws.dy, a3m);
                let wm = p[w2 + m];
                let dz3m = &mut ws.dz3[m * lanes..(m + 1) * lanes];
                for e in 0..lanes {
                    dz3m[e] = if a3m[e] > R::ZERO { ws.dy[e] * wm } else { R::ZERO };
                }
            }
            for m in 0..HEAD_HIDDEN {
                let dz3m = &ws.dz3[m * lanes..(m + 1) * lanes];
                grad[b + m] += crate::real::sum(dz3m);
                for j in 0..STATE {
                    grad[w + m * STATE + j] += dot(dz3m, &s.h[j * lanes..(j + 1) * lanes]);
                    axpy(&mut ws.dh[j * lanes..(j + 1) * lanes], p[w + m * STATE + j], dz3m);
                }
            }
        }
        // LSTM cell.
        let n = STATE * lanes;
        let (gi, rest) = s.gates.split_at(n);
        let (gf, rest) = rest.split_at(n);
        let (gg, go) = rest.split_at(n);
        {
            let (dgi, rest) = ws.dgates.split_at_mut(n);
            let (dgf, rest) = rest.split_at_mut(n);
            let (dgg, dgo) = rest.split_at_mut(n);
            for e in 0..n {
                let tc = s.tanh_c[e];
                let dh = ws.dh[e];
                let d_o = dh * tc;
                let dc = ws.dc[e] + dh * go[e] * (R::ONE - tc * tc);
                dgi[e] = dc * gg[e] * gi[e] * (R::ONE - gi[e]);
                dgf[e] = dc * c_prev[e] * gf[e] * (R::ONE - gf[e]);
                dgg[e] = dc * gi[e] * (R::ONE - gg[e] * gg[e]);
                dgo[e] = d_o * go[e] * (R::ONE - go[e]);
                ws.dc[e] = dc * gf[e]; // carried to t-1
            }
        }
        ws.da2.fill(R::ZERO);
        ws.dh_prev.fill(R::ZERO);
        for k in 0..GATES {
            let dgk = &ws.dgates[k * lanes..(k + 1) * lanes];
            let db = crate::real::sum(dgk);
            grad[lay.b_ih + k] += db;
            grad[lay.b_hh + k] += db;
            for j in 0..HIDDEN2 {
                grad[lay.w_ih + k * HIDDEN2 + j] += dot(dgk, &s.z2[j * lanes..(j + 1) * lanes]);
                axpy(
                    &mut ws.da2[j * lanes..(j + 1) * lanes],
                    p[lay.w_ih + k * HIDDEN2 + j],
                    dgk,
                );
            }
            for j in 0..STATE {
                grad[lay.w_hh + k * STATE + j] += dot(dgk, &h_prev[j * lanes..(j + 1) * lanes]);
                axpy(
                    &mut ws.dh_prev[j * lanes..(j + 1) * lanes],
                    p[lay.w_hh + k * STATE + j],
                    dgk,
                );
            }
        }
        std::mem::swap(&mut ws.dh, &mut ws.dh_prev);
        // Encoder layer 2 (z2 holds relu(z2)).
        for (v, &a) in ws.da2.iter_mut().zip(&s.z2) {
            if a <= R::ZERO {
                *v = R::ZERO;
            }
        }
        ws.da1.fill(R::ZERO);
        for o in 0..HIDDEN2 {
            let dz = &ws.da2[o * lanes..(o + 1) * lanes];
            grad[lay.b2 + o] += crate::real::sum(dz);
            for i in 0..HIDDEN1 {
                grad[lay.w2 + o * HIDDEN1 + i] += dot(dz, &s.z1[i * lanes..(i + 1) * lanes]);
                axpy(&mut ws.da1[i * lanes..(i + 1) * lanes], p[lay.w2 + o * HIDDEN1 + i], dz);
            }
        }
        // Encoder layer 1.
        for (v, &a) in ws.da1.iter_mut().zip(&s.z1) {
            if a <= R::ZERO {
                *v = R::ZERO;
            }
        }
        let x = &chunk.x[t * INPUT * lanes..(t + 1) * INPUT * lanes];
        for o in 0..HIDDEN1 {
            let dz = &ws.da1[o * lanes..(o + 1) * lanes];
            grad[lay.b1 + o] += crate::real::sum(dz);
            for i in 0..INPUT {
                grad[lay.w1 + o * INPUT + i] += dot(dz, &x[i * lanes..(i + 1) * lanes]);
            }
        }
    }
    sse
}

/// PyTorch's default initialisation: every tensor uniform in `±1/sqrt(fan_in)`, drawn from
/// `uniform` (a source of `U[0,1)`).
pub fn init_params(lay: &Layout, mut uniform: impl FnMut() -> f64) -> Vec<f32> {
    let mut p = vec![0.0f32; lay.total];
    for spec in lay.tensors() {
        let fan_in = if spec.name.starts_with("lstm") {
            STATE
        } else if spec.cols > 1 {
            spec.cols
        } else {
            // a bias: fan-in of its layer's weight
            match spec.name.as_str() {
                "enc1.bias" => INPUT,
                "enc2.bias" => HIDDEN1,
                n if n.ends_with(".0.bias") => STATE,
                _ => HEAD_HIDDEN,
            }
        };
        let bound = 1.0 / (fan_in as f64).sqrt();
        for v in &mut p[spec.offset..spec.offset + spec.rows * spec.cols] {
            *v = ((2.0 * uniform() - 1.0) * bound) as f32;
        }
    }
    // The final ReLU of a head passes no gradient while its output is negative, so a head that
    // starts negative never learns. Targets are scaled to unit root mean square, so start every
    // head's output bias at 1 (and its hidden biases slightly positive) to keep all heads alive.
    for l in 0..lay.num_candidates {
        let (_, b, _, b2) = lay.head(l);
        p[b2] = 1.0;
        for v in &mut p[b..b + HEAD_HIDDEN] {
            *v = v.abs();
        }
    }
    p
}
