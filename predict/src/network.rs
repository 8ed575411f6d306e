//! The paper's encoder–decoder (§III): Linear(8,10)+ReLU, Linear(10,6)+ReLU, an LSTM cell with
//! hidden size 6, then `L` heads of Linear(6,8)+ReLU, Linear(8,1)+ReLU reading the hidden state
//! at every step. Forward and backward are written by hand.
//!
//! The unit of work is a *block* of [`BLOCK`] trajectories advanced together: every activation is
//! a [`Lanes`] array, one value per trajectory, and a whole step of the network runs on values
//! held in vector registers (AVX intrinsics where the CPU has AVX2, portable loops elsewhere,
//! the same bits either way; see `chunk_pass`), with the weights unpacked once into fixed-size
//! arrays ([`Net`]). Two choices keep training fast:
//!
//! * the heads are differentiated during the forward pass (their gradient at step `t` needs only
//!   `h_t` and the targets of step `t`), so their activations are never stored; the backward pass
//!   over time then only carries the LSTM and the encoder;
//! * weight gradients are summed per lane ([`Net`] of [`Lanes`]) and reduced across lanes once
//!   per chunk, in a fixed order, so results do not depend on the thread count.
//!
//! Parameter shapes and the gate order (input, forget, cell, output) follow
//! `torch.nn.Linear` and `torch.nn.LSTMCell`, both biases of the LSTM included, so that
//! weights can be exchanged with PyTorch (see `predict/tests/fixtures/`).

use crate::real::{Real, Simd};

/// Width of the network input: the encoded observation `o_n(t)` ([`confmerge_env::HDV_OBS_DIM`]).
pub const INPUT: usize = 8;
/// Width of the first encoder layer.
pub const HIDDEN1: usize = 10;
/// Width of the second encoder layer, the LSTM's input size.
pub const HIDDEN2: usize = 6;
/// Size of the LSTM hidden state `h` and cell state `c`.
pub const STATE: usize = 6;
/// Rows of the LSTM gate tensors: four gates (input, forget, cell, output) of [`STATE`] each.
pub const GATES: usize = 4 * STATE;
/// Width of the hidden layer of each head.
pub const HEAD_HIDDEN: usize = 8;
const HEAD_SIZE: usize = HEAD_HIDDEN * STATE + HEAD_HIDDEN + HEAD_HIDDEN + 1;

pub use crate::real::{Lanes, BLOCK};

/// Offsets of every tensor in the flat parameter vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    /// Number of candidates `L`, one head each.
    pub num_candidates: usize,
    /// Offset of the first encoder layer's weight, `HIDDEN1 x INPUT` row-major.
    pub w1: usize,
    /// Offset of the first encoder layer's bias, [`HIDDEN1`] values.
    pub b1: usize,
    /// Offset of the second encoder layer's weight, `HIDDEN2 x HIDDEN1`.
    pub w2: usize,
    /// Offset of the second encoder layer's bias, [`HIDDEN2`] values.
    pub b2: usize,
    /// Offset of the LSTM input-to-gates weight, `GATES x HIDDEN2`.
    pub w_ih: usize,
    /// Offset of the LSTM input-to-gates bias, [`GATES`] values.
    pub b_ih: usize,
    /// Offset of the LSTM hidden-to-gates weight, `GATES x STATE`.
    pub w_hh: usize,
    /// Offset of the LSTM hidden-to-gates bias, [`GATES`] values (added to `b_ih`, as in PyTorch).
    pub b_hh: usize,
    /// Offset of the first head; the heads follow one another, [`Layout::head`] gives head `l`'s.
    pub heads: usize,
    /// Number of parameters, the length of the flat vector.
    pub total: usize,
}

/// Name, offset and shape `(rows, cols)` of a tensor, for checks and fixtures.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// PyTorch-style name, e.g. `enc1.weight` or `heads.0.2.bias`.
    pub name: String,
    /// Index of the tensor's first element in the flat parameter vector.
    pub offset: usize,
    /// Rows: output features of a weight, the length of a bias.
    pub rows: usize,
    /// Columns: input features of a weight, 1 for a bias.
    pub cols: usize,
}

impl Layout {
    /// The layout for `num_candidates` heads: encoder, LSTM, then the heads, in the order of
    /// [`Layout::tensors`].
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

/// One head: Linear(6,8)+ReLU, Linear(8,1) (the final ReLU is applied by the caller).
#[derive(Clone, Debug, PartialEq)]
pub struct Head<T> {
    w: [[T; STATE]; HEAD_HIDDEN],
    b: [T; HEAD_HIDDEN],
    w2: [T; HEAD_HIDDEN],
    b2: T,
}

/// Every tensor of the network in fixed-size arrays: `Net<R>` holds parameters, `Net<Lanes<R>>`
/// per-lane gradient sums. The flat vector (see [`Layout`]) stays the format for the optimiser
/// and the model file; [`Net::visit`] is the one place that maps between the two.
#[derive(Clone, Debug, PartialEq)]
pub struct Net<T> {
    w1: [[T; INPUT]; HIDDEN1],
    b1: [T; HIDDEN1],
    w2: [[T; HIDDEN1]; HIDDEN2],
    b2: [T; HIDDEN2],
    w_ih: [[T; HIDDEN2]; GATES],
    b_ih: [T; GATES],
    w_hh: [[T; STATE]; GATES],
    b_hh: [T; GATES],
    heads: Vec<Head<T>>,
}

impl<T: Copy> Net<T> {
    /// Every element set to `v`.
    pub fn filled(num_candidates: usize, v: T) -> Self {
        Self {
            w1: [[v; INPUT]; HIDDEN1],
            b1: [v; HIDDEN1],
            w2: [[v; HIDDEN1]; HIDDEN2],
            b2: [v; HIDDEN2],
            w_ih: [[v; HIDDEN2]; GATES],
            b_ih: [v; GATES],
            w_hh: [[v; STATE]; GATES],
            b_hh: [v; GATES],
            heads: vec![
                Head {
                    w: [[v; STATE]; HEAD_HIDDEN],
                    b: [v; HEAD_HIDDEN],
                    w2: [v; HEAD_HIDDEN],
                    b2: v,
                };
                num_candidates
            ],
        }
    }

    /// Number of heads, `L`.
    pub fn num_candidates(&self) -> usize {
        self.heads.len()
    }

    /// Calls `f(flat index, element)` for every element, in the order of [`Layout::tensors`].
    pub fn visit(&mut self, lay: &Layout, mut f: impl FnMut(usize, &mut T)) {
        let mut tensor = |offset: usize, values: &mut [T]| {
            for (i, v) in values.iter_mut().enumerate() {
                f(offset + i, v);
            }
        };
        tensor(lay.w1, self.w1.as_flattened_mut());
        tensor(lay.b1, &mut self.b1);
        tensor(lay.w2, self.w2.as_flattened_mut());
        tensor(lay.b2, &mut self.b2);
        tensor(lay.w_ih, self.w_ih.as_flattened_mut());
        tensor(lay.b_ih, &mut self.b_ih);
        tensor(lay.w_hh, self.w_hh.as_flattened_mut());
        tensor(lay.b_hh, &mut self.b_hh);
        for (l, head) in self.heads.iter_mut().enumerate() {
            let (w, b, w2, b2) = lay.head(l);
            tensor(w, head.w.as_flattened_mut());
            tensor(b, &mut head.b);
            tensor(w2, &mut head.w2);
            tensor(b2, std::slice::from_mut(&mut head.b2));
        }
    }
}

impl<R: Real> Net<R> {
    /// Unpacks a flat parameter vector laid out by `lay`.
    pub fn from_flat(params: &[R], lay: &Layout) -> Self {
        let mut net = Self::filled(lay.num_candidates, R::ZERO);
        net.load(params, lay);
        net
    }

    /// Refills from a flat parameter vector (no allocation when `L` is unchanged).
    pub fn load(&mut self, params: &[R], lay: &Layout) {
        assert_eq!(params.len(), lay.total, "parameter vector does not match the layout");
        if self.num_candidates() != lay.num_candidates {
            *self = Self::filled(lay.num_candidates, R::ZERO);
        }
        self.visit(lay, |i, v| *v = params[i]);
    }
}

impl<R: Real> Net<Lanes<R>> {
    /// Adds the lane sums (fixed order) into the flat gradient `grad`.
    fn reduce_into(&mut self, lay: &Layout, grad: &mut [R]) {
        self.visit(lay, |i, v| grad[i] += lane_sum(v));
    }
}

#[inline(always)]
fn zeros<R: Real, const N: usize>() -> [Lanes<R>; N] {
    [[R::ZERO; BLOCK]; N]
}

/// Loads an array of stored lanes.
#[inline(always)]
fn load_all<R: Real, V: Simd<R>, const N: usize>(a: &[Lanes<R>; N]) -> [V; N] {
    // Plain loops here and below: `std::array::from_fn` and iterator adapters are separate
    // functions that need not be inlined into the AVX2-compiled caller, and the intrinsics
    // inside them would then stay calls.
    let mut v = [V::zero(); N];
    for i in 0..N {
        v[i] = V::load(&a[i]);
    }
    v
}

/// Stores an array of lanes.
#[inline(always)]
fn store_all<R: Real, V: Simd<R>, const N: usize>(v: &[V; N], a: &mut [Lanes<R>; N]) {
    for i in 0..N {
        v[i].store(&mut a[i]);
    }
}

/// `acc += v` on stored lanes (a per-lane gradient sum).
#[inline(always)]
fn accumulate<R: Real, V: Simd<R>>(acc: &mut Lanes<R>, v: V) {
    V::load(acc).add(v).store(acc);
}

/// `b + sum_i w[i] x[i]`.
#[inline(always)]
fn neuron<R: Real, V: Simd<R>, const N: usize>(w: &[R; N], b: R, x: &[V; N]) -> V {
    let mut a = V::splat(b);
    for i in 0..N {
        a = a.mul_add_scalar(w[i], x[i]);
    }
    a
}

/// Sum of the lanes in a fixed order (pairwise halving).
#[inline(always)]
fn lane_sum<R: Real>(v: &Lanes<R>) -> R {
    let mut v = *v;
    let mut width = BLOCK;
    while width > 1 {
        width /= 2;
        for k in 0..width {
            v[k] += v[k + width];
        }
    }
    v[0]
}

/// Activations of one step of a block that the backward pass needs.
#[derive(Clone, Copy, Debug)]
struct BlockStep<R> {
    /// relu(z1) and relu(z2): the ReLU mask is recovered from them (a > 0 iff z > 0).
    z1: [Lanes<R>; HIDDEN1],
    z2: [Lanes<R>; HIDDEN2],
    /// Activated gates i, f, g, o.
    gates: [Lanes<R>; GATES],
    c: [Lanes<R>; STATE],
    tanh_c: [Lanes<R>; STATE],
    h: [Lanes<R>; STATE],
    /// d(loss)/d(h) from this step's heads.
    dh_heads: [Lanes<R>; STATE],
}

impl<R: Real> BlockStep<R> {
    fn zero() -> Self {
        Self {
            z1: zeros(),
            z2: zeros(),
            gates: zeros(),
            c: zeros(),
            tanh_c: zeros(),
            h: zeros(),
            dh_heads: zeros(),
        }
    }
}

/// Gate `k`'s input before its activation: `W_ih[k] z2 + W_hh[k] h + b_ih[k] + b_hh[k]`.
#[inline(always)]
fn gate_input<R: Real, V: Simd<R>>(net: &Net<R>, k: usize, z2: &[V; HIDDEN2], h_prev: &[V; STATE]) -> V {
    let mut a = neuron(&net.w_ih[k], net.b_ih[k] + net.b_hh[k], z2);
    for j in 0..STATE {
        a = a.mul_add_scalar(net.w_hh[k][j], h_prev[j]);
    }
    a
}

/// The recurrent state of a block, `h` and `c`.
type State<V> = ([V; STATE], [V; STATE]);

/// Encoder and LSTM cell for one step of a block: normalised input `x` and the previous state;
/// stores the activations in `s` and returns the new state.
#[inline(always)]
fn cell_forward<R: Real, V: Simd<R>>(
    net: &Net<R>,
    x: &[Lanes<R>; INPUT],
    (h_prev, c_prev): &State<V>,
    s: &mut BlockStep<R>,
) -> State<V> {
    let x: [V; INPUT] = load_all(x);
    let mut z1 = [V::zero(); HIDDEN1];
    for o in 0..HIDDEN1 {
        z1[o] = neuron(&net.w1[o], net.b1[o], &x).relu();
    }
    let mut z2 = [V::zero(); HIDDEN2];
    for o in 0..HIDDEN2 {
        z2[o] = neuron(&net.w2[o], net.b2[o], &z1).relu();
    }
    store_all(&z1, &mut s.z1);
    store_all(&z2, &mut s.z2);
    // The four gates of a state unit side by side: their exponentials are independent chains
    // of dependent operations, which the CPU overlaps when they sit in one straight run of
    // code (a loop over all gates one at a time left it waiting on each chain in turn).
    let mut gates = [V::zero(); GATES];
    for j in 0..STATE {
        let (i, f, g, o) = (j, STATE + j, 2 * STATE + j, 3 * STATE + j);
        let (ai, af, ag, ao) = (
            gate_input(net, i, &z2, h_prev),
            gate_input(net, f, &z2, h_prev),
            gate_input(net, g, &z2, h_prev),
            gate_input(net, o, &z2, h_prev),
        );
        gates[i] = ai.sigmoid();
        gates[f] = af.sigmoid();
        gates[g] = ag.tanh();
        gates[o] = ao.sigmoid();
    }
    store_all(&gates, &mut s.gates);
    let (mut h, mut c) = ([V::zero(); STATE], [V::zero(); STATE]);
    for j in 0..STATE {
        let (gi, gf, gg, go) = (gates[j], gates[STATE + j], gates[2 * STATE + j], gates[3 * STATE + j]);
        c[j] = gf.mul(c_prev[j]).add(gi.mul(gg));
        let tc = c[j].tanh();
        h[j] = go.mul(tc);
        tc.store(&mut s.tanh_c[j]);
    }
    store_all(&c, &mut s.c);
    store_all(&h, &mut s.h);
    (h, c)
}

/// Targets, mask and output slots of one step of a block, `L` each.
struct StepTargets<'a, R> {
    target: &'a [Lanes<R>],
    mask: &'a [Lanes<R>],
    z4: &'a mut [Lanes<R>],
}

/// Every head at one step: stores the outputs before the final ReLU into `io.z4` and adds the
/// squared errors to `sse`. With `grads = Some((g, scale))` it also adds the heads' weight
/// gradients (scaled by `scale`) to `g`, and returns d(loss)/d(h) (zero without).
#[inline(always)]
fn heads_step<R: Real, V: Simd<R>>(
    net: &Net<R>,
    mut grads: Option<(&mut Net<Lanes<R>>, R)>,
    h: &[V; STATE],
    io: StepTargets<'_, R>,
    sse: &mut V,
) -> [V; STATE] {
    let mut dh = [V::zero(); STATE];
    for (l, head) in net.heads.iter().enumerate() {
        let mut a3 = [V::zero(); HEAD_HIDDEN];
        for m in 0..HEAD_HIDDEN {
            a3[m] = neuron(&head.w[m], head.b[m], h).relu();
        }
        let z4 = neuron(&head.w2, head.b2, &a3);
        z4.store(&mut io.z4[l]);
        let (target, mask) = (V::load(&io.target[l]), V::load(&io.mask[l]));
        let d = z4.relu().sub(target);
        *sse = sse.add(mask.mul(d).mul(d));
        let Some((g, scale)) = grads.as_mut() else {
            continue;
        };
        let dy = V::splat(R::from_f64(2.0) * *scale)
            .mul(z4.sub(target))
            .mul(mask)
            .where_positive(z4);
        if dy.is_zero() {
            continue;
        }
        let g = &mut g.heads[l];
        accumulate(&mut g.b2, dy);
        for m in 0..HEAD_HIDDEN {
            accumulate(&mut g.w2[m], dy.mul(a3[m]));
            let dz3 = dy.mul(V::splat(head.w2[m])).where_positive(a3[m]);
            accumulate(&mut g.b[m], dz3);
            for j in 0..STATE {
                accumulate(&mut g.w[m][j], dz3.mul(h[j]));
                dh[j] = dh[j].mul_add_scalar(head.w[m][j], dz3);
            }
        }
    }
    dh
}

/// Every head's output before the final ReLU at one step, into `z4`, for inference: the
/// arithmetic of [`heads_step`], head by head and operation by operation (so the same bits),
/// done for two heads side by side. Each output is a chain of dependent additions; one head at
/// a time, the CPU waited on each chain in turn (four at a time spill registers, and were
/// slower than one). Measured by `cargo bench --bench speed -- lstm_stream_step` on a 2-core
/// AMD EPYC: 848 ns a step of 8 HDVs before this and the gate order of [`cell_forward`], 762 ns
/// after.
#[inline(always)]
fn heads_forward<R: Real, V: Simd<R>>(net: &Net<R>, h: &[V; STATE], z4: &mut [Lanes<R>]) {
    let l_count = net.heads.len();
    let mut first = 0;
    while first + 2 <= l_count {
        head_group::<R, V, 2>(net, first, h, z4);
        first += 2;
    }
    while first < l_count {
        head_group::<R, V, 1>(net, first, h, z4);
        first += 1;
    }
}

/// Heads `first..first + G` of [`heads_forward`].
#[inline(always)]
fn head_group<R: Real, V: Simd<R>, const G: usize>(net: &Net<R>, first: usize, h: &[V; STATE], z4: &mut [Lanes<R>]) {
    let heads = &net.heads[first..first + G];
    let mut a3 = [[V::zero(); HEAD_HIDDEN]; G];
    for q in 0..G {
        for m in 0..HEAD_HIDDEN {
            a3[q][m] = neuron(&heads[q].w[m], heads[q].b[m], h).relu();
        }
    }
    let mut out = [V::zero(); G];
    for q in 0..G {
        out[q] = V::splat(heads[q].b2);
    }
    for m in 0..HEAD_HIDDEN {
        for q in 0..G {
            out[q] = out[q].mul_add_scalar(heads[q].w2[m], a3[q][m]);
        }
    }
    for q in 0..G {
        out[q].store(&mut z4[first + q]);
    }
}

/// Backward of the LSTM cell and the encoder at one step. `dh` and `dc` come in as the
/// gradients carried from step `t+1` and leave as those for step `t-1`.
#[inline(always)]
fn cell_backward<R: Real, V: Simd<R>>(
    net: &Net<R>,
    g: &mut Net<Lanes<R>>,
    x: &[Lanes<R>; INPUT],
    s: &BlockStep<R>,
    (h_prev, c_prev): &State<V>,
    dh: &mut [V; STATE],
    dc: &mut [V; STATE],
) {
    let one = V::splat(R::ONE);
    let gates: [V; GATES] = load_all(&s.gates);
    let dh_heads: [V; STATE] = load_all(&s.dh_heads);
    let mut dgates = [V::zero(); GATES];
    for j in 0..STATE {
        let (gi, gf, gg, go) = (gates[j], gates[STATE + j], gates[2 * STATE + j], gates[3 * STATE + j]);
        let tc = V::load(&s.tanh_c[j]);
        let dh_t = dh[j].add(dh_heads[j]);
        let d_o = dh_t.mul(tc);
        let dc_t = dc[j].add(dh_t.mul(go).mul(one.sub(tc.mul(tc))));
        dgates[j] = dc_t.mul(gg).mul(gi).mul(one.sub(gi));
        dgates[STATE + j] = dc_t.mul(c_prev[j]).mul(gf).mul(one.sub(gf));
        dgates[2 * STATE + j] = dc_t.mul(gi).mul(one.sub(gg.mul(gg)));
        dgates[3 * STATE + j] = d_o.mul(go).mul(one.sub(go));
        dc[j] = dc_t.mul(gf);
    }
    let z2: [V; HIDDEN2] = load_all(&s.z2);
    let mut da2 = [V::zero(); HIDDEN2];
    let mut dh_prev = [V::zero(); STATE];
    for k in 0..GATES {
        let dg = dgates[k];
        accumulate(&mut g.b_ih[k], dg);
        accumulate(&mut g.b_hh[k], dg);
        for j in 0..HIDDEN2 {
            accumulate(&mut g.w_ih[k][j], dg.mul(z2[j]));
            da2[j] = da2[j].mul_add_scalar(net.w_ih[k][j], dg);
        }
        for j in 0..STATE {
            accumulate(&mut g.w_hh[k][j], dg.mul(h_prev[j]));
            dh_prev[j] = dh_prev[j].mul_add_scalar(net.w_hh[k][j], dg);
        }
    }
    *dh = dh_prev;
    let z1: [V; HIDDEN1] = load_all(&s.z1);
    let mut da1 = [V::zero(); HIDDEN1];
    for o in 0..HIDDEN2 {
        let dz = da2[o].where_positive(z2[o]);
        accumulate(&mut g.b2[o], dz);
        for i in 0..HIDDEN1 {
            accumulate(&mut g.w2[o][i], dz.mul(z1[i]));
            da1[i] = da1[i].mul_add_scalar(net.w2[o][i], dz);
        }
    }
    let x: [V; INPUT] = load_all(x);
    for o in 0..HIDDEN1 {
        let dz = da1[o].where_positive(z1[o]);
        accumulate(&mut g.b1[o], dz);
        for i in 0..INPUT {
            accumulate(&mut g.w1[o][i], dz.mul(x[i]));
        }
    }
}

/// A chunk of trajectories laid out for the network in blocks of [`BLOCK`] lanes: normalised
/// inputs `[block][t]`, targets and mask `[block][t][L]`. Lanes past `lanes` and steps past a
/// trajectory's end are zero with zero mask. Buffers are reused by [`Chunk::reset`].
#[derive(Clone, Debug, Default)]
pub struct Chunk<R> {
    lanes: usize,
    steps: usize,
    num_candidates: usize,
    x: Vec<[Lanes<R>; INPUT]>,
    target: Vec<Lanes<R>>,
    mask: Vec<Lanes<R>>,
}

impl<R: Real> Chunk<R> {
    /// Empties the chunk for `lanes` trajectories of at most `steps` steps and `L` candidates.
    pub fn reset(&mut self, lanes: usize, steps: usize, num_candidates: usize) {
        let cells = lanes.div_ceil(BLOCK) * steps;
        self.lanes = lanes;
        self.steps = steps;
        self.num_candidates = num_candidates;
        self.x.clear();
        self.x.resize(cells, zeros());
        self.target.clear();
        self.target.resize(cells * num_candidates, [R::ZERO; BLOCK]);
        self.mask.clear();
        self.mask.resize(cells * num_candidates, [R::ZERO; BLOCK]);
    }

    /// Sets step `t` of trajectory `lane`: normalised input, and per candidate the target and
    /// the mask (1 where the target counts, 0 where it does not).
    #[inline]
    pub fn set_step(&mut self, lane: usize, t: usize, x: &[R; INPUT], target: &[R], mask: &[R]) {
        let (cell, k) = ((lane / BLOCK) * self.steps + t, lane % BLOCK);
        for i in 0..INPUT {
            self.x[cell][i][k] = x[i];
        }
        let row = cell * self.num_candidates;
        for l in 0..self.num_candidates {
            self.target[row + l][k] = target[l];
            self.mask[row + l][k] = mask[l];
        }
    }

    /// A chunk from lane-major arrays: `x` `[t][8][lanes]`, `target` and `mask` `[t][L][lanes]`.
    pub fn from_lane_major(
        lanes: usize,
        steps: usize,
        num_candidates: usize,
        x: &[R],
        target: &[R],
        mask: &[R],
    ) -> Self {
        let mut c = Self::default();
        c.reset(lanes, steps, num_candidates);
        let pick = |v: &[R], dim: usize, t: usize, lane: usize| -> Vec<R> {
            (0..dim).map(|k| v[(t * dim + k) * lanes + lane]).collect()
        };
        for t in 0..steps {
            for lane in 0..lanes {
                let xs: [R; INPUT] = pick(x, INPUT, t, lane).try_into().expect("INPUT features");
                c.set_step(
                    lane,
                    t,
                    &xs,
                    &pick(target, num_candidates, t, lane),
                    &pick(mask, num_candidates, t, lane),
                );
            }
        }
        c
    }

    /// Number of trajectories, one lane each (the last block is padded to [`BLOCK`] lanes).
    pub fn lanes(&self) -> usize {
        self.lanes
    }

    /// Steps per lane, room for the longest trajectory; shorter ones are padded with zero mask.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Number of targets that count (the sum of the mask).
    pub fn num_targets(&self) -> f64 {
        self.mask.iter().flatten().map(|m| m.to_f64()).sum()
    }

    /// Steps of block `block` up to its last target that counts.
    fn block_steps(&self, block: usize) -> usize {
        let l_count = self.num_candidates;
        let cells = &self.mask[block * self.steps * l_count..(block + 1) * self.steps * l_count];
        (0..self.steps)
            .rev()
            .find(|&t| {
                cells[t * l_count..(t + 1) * l_count]
                    .iter()
                    .any(|m| *m != [R::ZERO; BLOCK])
            })
            .map_or(0, |t| t + 1)
    }
}

/// Buffers of a chunk pass, reused across calls.
#[derive(Clone, Debug)]
pub struct Workspace<R> {
    net: Net<R>,
    grads: Net<Lanes<R>>,
    /// One block's activations `[t]`.
    steps: Vec<BlockStep<R>>,
    /// Head outputs before the final ReLU, `[block][t][L]`.
    outputs: Vec<Lanes<R>>,
    chunk_steps: usize,
    num_candidates: usize,
}

impl<R: Real> Default for Workspace<R> {
    fn default() -> Self {
        Self {
            net: Net::filled(0, R::ZERO),
            grads: Net::filled(0, [R::ZERO; BLOCK]),
            steps: Vec::new(),
            outputs: Vec::new(),
            chunk_steps: 0,
            num_candidates: 0,
        }
    }
}

impl<R: Real> Workspace<R> {
    /// Output of head `l` for trajectory `lane` at step `t` after a chunk pass, before scaling
    /// and the final ReLU.
    #[inline]
    pub fn output(&self, lane: usize, t: usize, l: usize) -> R {
        let cell = (lane / BLOCK) * self.chunk_steps + t;
        self.outputs[cell * self.num_candidates + l][lane % BLOCK]
    }
}

/// Forward (and, with `grad = Some((grad, scale))`, backward) over every block of a chunk;
/// returns the masked SSE.
///
/// Where the CPU has AVX2 (and `R` is `f32`) this runs [`Real::Fast`], AVX intrinsics in a
/// function compiled for AVX2; elsewhere the portable [`Lanes`] arithmetic. Both do the same
/// IEEE operations lane by lane (no fused multiply-add), so they give bit-identical results
/// (tested): a model trains the same on any machine.
fn chunk_pass<R: Real>(
    p: &[R],
    lay: &Layout,
    chunk: &Chunk<R>,
    ws: &mut Workspace<R>,
    grad: Option<(&mut [R], R)>,
) -> R {
    #[cfg(target_arch = "x86_64")]
    if R::fast_available() {
        #[allow(unsafe_code)]
        // SAFETY: `chunk_pass_avx2` needs AVX2, which `fast_available` has just checked.
        return unsafe { chunk_pass_avx2(p, lay, chunk, ws, grad) };
    }
    chunk_pass_with::<R, Lanes<R>>(p, lay, chunk, ws, grad)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn chunk_pass_avx2<R: Real>(
    p: &[R],
    lay: &Layout,
    chunk: &Chunk<R>,
    ws: &mut Workspace<R>,
    grad: Option<(&mut [R], R)>,
) -> R {
    chunk_pass_with::<R, R::Fast>(p, lay, chunk, ws, grad)
}

/// [`forward_backward_chunk`] on the portable code path only (to test that the fast path agrees).
#[doc(hidden)]
pub fn forward_backward_chunk_portable<R: Real>(
    p: &[R],
    lay: &Layout,
    chunk: &Chunk<R>,
    ws: &mut Workspace<R>,
    grad: &mut [R],
    scale: R,
) -> R {
    chunk_pass_with::<R, Lanes<R>>(p, lay, chunk, ws, Some((grad, scale)))
}

#[inline(always)]
fn chunk_pass_with<R: Real, V: Simd<R>>(
    p: &[R],
    lay: &Layout,
    chunk: &Chunk<R>,
    ws: &mut Workspace<R>,
    grad: Option<(&mut [R], R)>,
) -> R {
    let l_count = lay.num_candidates;
    assert_eq!(chunk.num_candidates, l_count, "chunk and layout disagree on L");
    ws.net.load(p, lay);
    if ws.grads.num_candidates() != l_count {
        ws.grads = Net::filled(l_count, [R::ZERO; BLOCK]);
    }
    ws.grads.visit(lay, |_, v| *v = [R::ZERO; BLOCK]);
    ws.chunk_steps = chunk.steps;
    ws.num_candidates = l_count;
    ws.outputs.clear();
    ws.outputs.resize(chunk.target.len(), [R::ZERO; BLOCK]);
    ws.steps.resize(chunk.steps, BlockStep::zero());
    let scale = grad.as_ref().map(|g| g.1);
    let mut sse = V::zero();
    let zero_state: State<V> = ([V::zero(); STATE], [V::zero(); STATE]);
    for block in 0..chunk.lanes.div_ceil(BLOCK) {
        // Training stops after the block's last target; inference predicts every step.
        let steps = if scale.is_some() {
            chunk.block_steps(block)
        } else {
            chunk.steps
        };
        let first_cell = block * chunk.steps;
        let mut state = zero_state;
        for t in 0..steps {
            let cell = first_cell + t;
            let s = &mut ws.steps[t];
            state = cell_forward(&ws.net, &chunk.x[cell], &state, s);
            let rows = cell * l_count..(cell + 1) * l_count;
            let io = StepTargets {
                target: &chunk.target[rows.clone()],
                mask: &chunk.mask[rows.clone()],
                z4: &mut ws.outputs[rows],
            };
            let grads = scale.map(|scale| (&mut ws.grads, scale));
            let dh = heads_step(&ws.net, grads, &state.0, io, &mut sse);
            store_all(&dh, &mut s.dh_heads);
        }
        if scale.is_some() {
            let (mut dh, mut dc) = ([V::zero(); STATE], [V::zero(); STATE]);
            for t in (0..steps).rev() {
                let prev = match t.checked_sub(1) {
                    Some(prev) => (load_all(&ws.steps[prev].h), load_all(&ws.steps[prev].c)),
                    None => zero_state,
                };
                let x = &chunk.x[first_cell + t];
                cell_backward(&ws.net, &mut ws.grads, x, &ws.steps[t], &prev, &mut dh, &mut dc);
            }
        }
    }
    if let Some((grad, _)) = grad {
        ws.grads.reduce_into(lay, grad);
    }
    let mut total = [R::ZERO; BLOCK];
    sse.store(&mut total);
    lane_sum(&total)
}

/// Forward over a whole chunk; returns the masked sum of squared errors. The head outputs are
/// then in [`Workspace::output`].
pub fn forward_chunk<R: Real>(p: &[R], lay: &Layout, chunk: &Chunk<R>, ws: &mut Workspace<R>) -> R {
    chunk_pass(p, lay, chunk, ws, None)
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
    chunk_pass(p, lay, chunk, ws, Some((grad, scale)))
}

/// Closed-loop inference: the recurrent state of a fixed number of trajectories, advanced one
/// step at a time, block by block. Buffers are sized by [`BlockStream::reset`]; `step`
/// allocates nothing.
#[derive(Clone, Debug)]
pub struct BlockStream<R> {
    net: Net<R>,
    lanes: usize,
    /// Blocks before this one are retired: no longer advanced (see [`BlockStream::retire`]).
    first_block: usize,
    /// Per block: the next normalised input, and the step buffers holding the state `h`, `c`.
    x: Vec<[Lanes<R>; INPUT]>,
    state: Vec<BlockStep<R>>,
    /// Head outputs before the final ReLU, `[block][L]`.
    z4: Vec<Lanes<R>>,
}

impl<R: Real> BlockStream<R> {
    /// A stream running the network with flat parameters `params` laid out by `lay`; it holds
    /// no trajectories until [`BlockStream::reset`].
    pub fn new(params: &[R], lay: &Layout) -> Self {
        let mut s = Self {
            net: Net::from_flat(params, lay),
            lanes: 0,
            first_block: 0,
            x: Vec::new(),
            state: Vec::new(),
            z4: Vec::new(),
        };
        s.reset(0);
        s
    }

    /// Starts over with `lanes` trajectories, every state zero.
    pub fn reset(&mut self, lanes: usize) {
        self.lanes = 0;
        self.first_block = 0;
        self.x.clear();
        self.state.clear();
        self.z4.clear();
        self.grow(lanes);
    }

    /// Makes room for `lanes` trajectories in all (with [`BlockStream::grow`]) without
    /// allocating later.
    pub fn reserve(&mut self, lanes: usize) {
        let blocks = lanes.div_ceil(BLOCK);
        self.x.reserve(blocks);
        self.state.reserve(blocks);
        self.z4.reserve(blocks * self.net.num_candidates());
    }

    /// Adds trajectories up to `lanes` in all, each new one starting from the zero state (a
    /// vehicle that has just come into view); the others keep theirs. Allocates nothing within
    /// the [`BlockStream::reserve`]d room.
    pub fn grow(&mut self, lanes: usize) {
        if lanes <= self.lanes {
            return;
        }
        // Lanes of the last block beyond the old count have been stepped on zero inputs: zero
        // their state so that they start afresh.
        for lane in self.lanes..lanes.min(self.x.len() * BLOCK) {
            let (block, k) = (lane / BLOCK, lane % BLOCK);
            let st = &mut self.state[block];
            for i in 0..STATE {
                st.h[i][k] = R::ZERO;
                st.c[i][k] = R::ZERO;
            }
            for i in 0..INPUT {
                self.x[block][i][k] = R::ZERO;
            }
        }
        let blocks = lanes.div_ceil(BLOCK);
        self.lanes = lanes;
        self.x.resize(blocks, zeros());
        self.state.resize(blocks, BlockStep::zero());
        self.z4.resize(blocks * self.net.num_candidates(), [R::ZERO; BLOCK]);
    }

    /// Trajectories `0..lanes` need no more steps (their vehicles have passed every
    /// candidate): whole blocks of them are skipped from now on, their outputs left as they
    /// were.
    pub fn retire(&mut self, lanes: usize) {
        self.first_block = self.first_block.max(lanes / BLOCK);
    }

    /// Number of trajectories since the last [`BlockStream::reset`].
    pub fn lanes(&self) -> usize {
        self.lanes
    }

    /// Sets the normalised input of trajectory `lane` for the next step.
    #[inline]
    pub fn set_input(&mut self, lane: usize, x: &[R; INPUT]) {
        let block = &mut self.x[lane / BLOCK];
        for i in 0..INPUT {
            block[i][lane % BLOCK] = x[i];
        }
    }

    /// Advances every trajectory by the inputs set since the last step (on the fast path where
    /// the CPU allows, as [`forward_chunk`] does).
    pub fn step(&mut self) {
        #[cfg(target_arch = "x86_64")]
        if R::fast_available() {
            #[allow(unsafe_code)]
            // SAFETY: `step_avx2` needs AVX2, which `fast_available` has just checked.
            unsafe {
                self.step_avx2()
            };
            return;
        }
        self.step_with::<Lanes<R>>();
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn step_avx2(&mut self) {
        self.step_with::<R::Fast>();
    }

    #[inline(always)]
    fn step_with<V: Simd<R>>(&mut self) {
        let l_count = self.net.num_candidates();
        let skip = self.first_block;
        for (block, (x, state)) in self.x.iter().zip(self.state.iter_mut()).enumerate().skip(skip) {
            let prev: State<V> = (load_all(&state.h), load_all(&state.c));
            let (h, _) = cell_forward(&self.net, x, &prev, state);
            heads_forward(&self.net, &h, &mut self.z4[block * l_count..(block + 1) * l_count]);
        }
    }

    /// Output of head `l` for trajectory `lane` after the last step, before the final ReLU.
    #[inline]
    pub fn output(&self, lane: usize, l: usize) -> R {
        self.z4[(lane / BLOCK) * self.net.num_candidates() + l][lane % BLOCK]
    }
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
