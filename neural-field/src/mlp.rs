//! A fully connected ReLU network with one linear output: the head of the fast model and
//! the whole of the reference model. The fast model's head may smooth its ReLU (see
//! [`Mlp::smoothing`]). Batched forward/backward for training through
//! `matrixmultiply`'s sgemm (the maintained GEMM kernel `ndarray` uses); a per-point
//! forward with the input gradient for queries, on stack buffers, allocation-free.
//!
//! Weights follow PyTorch's `nn.Linear` layout (`[out, in]`, row-major) so a model
//! trained there loads unchanged.

use crate::{invalid, InvalidSetting};
use rand::Rng;

#[cfg(target_arch = "x86_64")]
mod head_avx2;
#[cfg(target_arch = "x86_64")]
pub(crate) use head_avx2::horizontal_sum;

/// Widest layer a query can evaluate on its stack buffers.
pub const MAX_WIDTH: usize = 512;
/// Most layers (hidden + output) a query can evaluate.
pub const MAX_LAYERS: usize = 8;

/// Layer sizes and all weights and biases in one flat vector (for the optimiser).
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// `[inputs, hidden..., 1]`.
    pub sizes: Vec<usize>,
    /// Layer after layer: weight `[out, in]`, then bias `[out]`.
    pub params: Vec<f32>,
    /// The hidden units' ReLU is smoothed on `[-c, c]` of the pre-activation, with `c`
    /// this: 0 below, `(z + c)^2 / 4c` between, `z` above. Its slope is then continuous,
    /// so the network's input gradient no longer jumps where a unit switches on; 0 is
    /// the plain ReLU.
    pub smoothing: f32,
}

impl Mlp {
    /// `inputs -> hidden_layers x hidden_width -> 1`, zero parameters.
    pub fn new(inputs: usize, hidden_width: usize, hidden_layers: usize) -> Self {
        let mut sizes = vec![inputs];
        sizes.extend(std::iter::repeat_n(hidden_width, hidden_layers));
        sizes.push(1);
        let count = sizes.windows(2).map(|w| w[1] * w[0] + w[1]).sum();
        Self { sizes, params: vec![0.0; count], smoothing: 0.0 }
    }

    /// The same network with its ReLU smoothed by `c` (see [`Mlp::smoothing`]).
    pub fn with_smoothing(mut self, c: f32) -> Self {
        self.smoothing = c;
        self
    }

    pub fn validate_shape(inputs: usize, hidden_width: usize, hidden_layers: usize) -> Result<(), InvalidSetting> {
        if !(1..=MAX_WIDTH).contains(&inputs) || !(1..=MAX_WIDTH).contains(&hidden_width) {
            return Err(invalid(
                "hidden_width",
                format!("layer widths must be 1..={MAX_WIDTH}, got {inputs} inputs and {hidden_width} hidden"),
            ));
        }
        if hidden_layers + 1 > MAX_LAYERS {
            return Err(invalid(
                "hidden_layers",
                format!("at most {} hidden layers, got {hidden_layers}", MAX_LAYERS - 1),
            ));
        }
        Ok(())
    }

    pub fn layers(&self) -> usize {
        self.sizes.len() - 1
    }

    /// Offsets of layer `l`'s weight and bias in [`Self::params`].
    pub fn offsets(&self, l: usize) -> (usize, usize) {
        let mut at = 0;
        for w in self.sizes.windows(2).take(l) {
            at += w[1] * w[0] + w[1];
        }
        (at, at + self.sizes[l + 1] * self.sizes[l])
    }

    pub fn weight(&self, l: usize) -> &[f32] {
        let (w, b) = self.offsets(l);
        &self.params[w..b]
    }

    pub fn bias(&self, l: usize) -> &[f32] {
        let (_, b) = self.offsets(l);
        &self.params[b..b + self.sizes[l + 1]]
    }

    /// PyTorch's default `nn.Linear` initialisation: uniform in +-1/sqrt(fan_in).
    pub fn initialise(&mut self, rng: &mut impl Rng) {
        for l in 0..self.layers() {
            let bound = 1.0 / (self.sizes[l] as f32).sqrt();
            let (w, _) = self.offsets(l);
            let n = self.sizes[l + 1] * (self.sizes[l] + 1);
            for p in &mut self.params[w..w + n] {
                *p = rng.random_range(-bound..bound);
            }
        }
    }

    /// Output and d output / d input for one input vector, allocation-free.
    #[inline(always)]
    pub fn eval_with_input_gradient(&self, input: &[f32], d_input: &mut [f32]) -> f32 {
        // Stack buffers sized for small heads keep their zeroing cheap.
        let widest = self.sizes.iter().copied().max().unwrap_or(1);
        match (widest, self.layers()) {
            (..=32, ..=4) => self.eval_sized::<32, 4>(input, d_input),
            (..=64, ..=4) => self.eval_sized::<64, 4>(input, d_input),
            _ => self.eval_sized::<MAX_WIDTH, MAX_LAYERS>(input, d_input),
        }
    }

    /// [`Mlp::eval_with_input_gradient`] for a head of one hidden layer whose sizes are
    /// known when compiling (`I` inputs, `H` hidden units): every loop has a constant
    /// trip count, so the forward dot products and the backward row updates become
    /// straight runs of vector multiply-adds with no bounds checks or remainders. The
    /// fast model's default head (32 -> 16 -> 1) takes this path; it computes exactly
    /// what the general path does, in the same order per output.
    #[inline(always)]
    pub fn eval_one_hidden<const I: usize, const H: usize>(&self, input: &[f32; I], d_input: &mut [f32; I]) -> f32 {
        let (w1, b1, w2, b2) = self.one_hidden_parts::<I, H>();
        let mut y = b2;
        // d y / d (pre-activation) of each hidden unit: its output weight where active.
        let mut g = [0f32; H];
        for o in 0..H {
            let row: &[f32; I] = w1[o * I..(o + 1) * I].try_into().expect("I weights per row");
            let (a, slope) = activate(b1[o] + dot(row, input), self.smoothing);
            y += w2[o] * a;
            g[o] = w2[o] * slope;
        }
        *d_input = input_gradient_by_rows::<I, H>(w1, &g);
        y
    }

    /// A one-hidden-layer head's parameters: first-layer weights (row by hidden unit),
    /// hidden biases, output weights and output bias.
    #[inline(always)]
    fn one_hidden_parts<const I: usize, const H: usize>(&self) -> (&[f32], &[f32; H], &[f32; H], f32) {
        debug_assert_eq!(self.sizes, [I, H, 1]);
        let (w1, rest) = self.params.split_at(I * H);
        let (b1, rest) = rest.split_at(H);
        let (w2, b2) = rest.split_at(H);
        (w1, b1.try_into().expect("H biases"), w2.try_into().expect("H weights"), b2[0])
    }

    /// The first layer's weights input by input (`[i][o]`), for
    /// [`Mlp::eval_one_hidden_by_input`]: a batch query transposes them once.
    pub fn first_layer_by_input<const I: usize, const H: usize>(&self) -> [[f32; H]; I] {
        debug_assert_eq!(self.sizes, [I, H, 1]);
        std::array::from_fn(|i| std::array::from_fn(|o| self.params[o * I + i]))
    }

    /// [`Mlp::eval_one_hidden`] with the forward pass over `w1_by_input` (from
    /// [`Mlp::first_layer_by_input`]): each input adds its column to all hidden units at
    /// once, so the forward pass is whole-vector multiply-adds with no horizontal sum per
    /// unit (the backward pass already runs row by row). The same numbers up to the
    /// order of the forward sums.
    #[inline(always)]
    pub fn eval_one_hidden_by_input<const I: usize, const H: usize>(
        &self,
        w1_by_input: &[[f32; H]; I],
        input: &[f32; I],
        d_input: &mut [f32; I],
    ) -> f32 {
        let (w1, b1, w2, b2) = self.one_hidden_parts::<I, H>();
        // Four partial sums over interleaved inputs, so the multiply-adds form four
        // independent chains a quarter as long (the query waits on this chain).
        let (mut z0, mut z1, mut z2, mut z3) = (*b1, [0f32; H], [0f32; H], [0f32; H]);
        let (columns, inputs) = (w1_by_input.chunks_exact(4), input.chunks_exact(4));
        for (column, &x) in columns.remainder().iter().zip(inputs.remainder()) {
            for o in 0..H {
                z0[o] += x * column[o];
            }
        }
        for (columns, x) in columns.zip(inputs) {
            for o in 0..H {
                z0[o] += x[0] * columns[0][o];
                z1[o] += x[1] * columns[1][o];
                z2[o] += x[2] * columns[2][o];
                z3[o] += x[3] * columns[3][o];
            }
        }
        let mut z = [0f32; H];
        for o in 0..H {
            z[o] = (z0[o] + z1[o]) + (z2[o] + z3[o]);
        }
        let mut g = [0f32; H];
        let mut terms = [0f32; H];
        for o in 0..H {
            let (a, slope) = activate(z[o], self.smoothing);
            terms[o] = w2[o] * a;
            g[o] = w2[o] * slope;
        }
        *d_input = input_gradient_by_rows_split::<I, H>(w1, &g);
        b2 + terms.iter().sum::<f32>()
    }

    /// Adds d (q . d y / d input) / d params to `d_params` and d (q . d y / d input) /
    /// d input to `d_input`, for a head of at most one hidden layer: the gradient of a
    /// loss on the head's input gradient, where `q` is d loss / d (d y / d input). With
    /// one hidden layer, d y / d input = W1' (s(z) * w2) for the units' slopes s, so the
    /// loss reaches W1 through q and w2 through W1 q; through the pre-activations z it
    /// also reaches the biases, W1 and the input by the slope's derivative, which is
    /// 1 / 2c inside a smoothed ReLU's bend and zero elsewhere (so nothing for a plain
    /// ReLU). Deeper heads would need a second-order pass (the caller refuses them).
    pub fn backward_input_gradient(&self, input: &[f32], q: &[f32], d_params: &mut [f32], d_input: &mut [f32]) {
        let n_in = self.sizes[0];
        debug_assert!(self.layers() <= 2 && input.len() == n_in && q.len() == n_in && d_input.len() == n_in);
        if self.layers() == 1 {
            axpy(1.0, q, &mut d_params[..n_in]);
            return;
        }
        let h = self.sizes[1];
        let (w1, rest) = self.params.split_at(n_in * h);
        let (b1, w2) = (&rest[..h], &rest[h..2 * h]);
        let (d_w1, d_rest) = d_params.split_at_mut(n_in * h);
        let (d_b1, d_w2) = d_rest.split_at_mut(h);
        for o in 0..h {
            let row = &w1[o * n_in..(o + 1) * n_in];
            let z = b1[o] + dot(row, input);
            let (_, slope) = activate(z, self.smoothing);
            if slope == 0.0 {
                continue;
            }
            let row_q = dot(row, q);
            axpy(w2[o] * slope, q, &mut d_w1[o * n_in..(o + 1) * n_in]);
            d_w2[o] += slope * row_q;
            let bend = slope_derivative(z, self.smoothing);
            if bend != 0.0 {
                let through_z = w2[o] * row_q * bend;
                axpy(through_z, input, &mut d_w1[o * n_in..(o + 1) * n_in]);
                d_b1[o] += through_z;
                axpy(through_z, row, d_input);
            }
        }
    }

    #[inline(always)]
    fn eval_sized<const W: usize, const L: usize>(&self, input: &[f32], d_input: &mut [f32]) -> f32 {
        let layers = self.layers();
        // Post-activation values of every hidden layer, kept for the backward pass.
        let mut acts = [[0f32; W]; L];
        let mut at = 0;
        for l in 0..layers {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let w = &self.params[at..at + n_in * n_out];
            let b = &self.params[at + n_in * n_out..at + n_in * n_out + n_out];
            at += n_in * n_out + n_out;
            let (before, after) = acts.split_at_mut(l);
            let x: &[f32] = if l == 0 { input } else { &before[l - 1][..n_in] };
            let out = &mut after[0][..n_out];
            for o in 0..n_out {
                let z = b[o] + dot(&w[o * n_in..(o + 1) * n_in], x);
                out[o] = if l + 1 < layers { activate(z, self.smoothing).0 } else { z };
            }
        }
        let y = acts[layers - 1][0];
        // Backward: g holds d y / d (pre-activation) of the layer above.
        let mut g = [0f32; W];
        let mut g_in = [0f32; W];
        g[0] = 1.0;
        for l in (0..layers).rev() {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let (w_at, _) = self.offsets(l);
            let w = &self.params[w_at..w_at + n_in * n_out];
            g_in[..n_in].fill(0.0);
            for o in 0..n_out {
                if g[o] != 0.0 {
                    axpy(g[o], &w[o * n_in..(o + 1) * n_in], &mut g_in[..n_in]);
                }
            }
            if l == 0 {
                d_input.copy_from_slice(&g_in[..n_in]);
            } else {
                for i in 0..n_in {
                    g[i] = g_in[i] * slope_of_output(acts[l - 1][i], self.smoothing);
                }
            }
        }
        y
    }
}

/// The hidden units' activation of pre-activation `z` and its slope: ReLU smoothed on
/// `[-c, c]` (see [`Mlp::smoothing`]); with `c = 0`, the plain ReLU. Without branches on
/// `z` (t is `z + c` held to the bend), so the batched passes' loops stay vectorised.
#[inline(always)]
fn activate(z: f32, c: f32) -> (f32, f32) {
    if c == 0.0 {
        return if z > 0.0 { (z, 1.0) } else { (0.0, 0.0) };
    }
    // One division, the same for every unit, so it leaves the callers' loops; max and
    // min rather than f32::clamp, whose check of its bounds stays in the loop.
    let slope = (z + c).max(0.0).min(2.0 * c) * (0.5 / c);
    // t^2 / 4c = t * slope / 2 = c * slope^2.
    (c * slope * slope + (z - c).max(0.0), slope)
}

/// The activation's slope from its output `a` (what the batched pass keeps): `a` is
/// `t^2 / 4c` inside the bend, where the slope `t / 2c` is `sqrt(a / c)`, and at least
/// `c` above it, where the slope is 1.
#[inline(always)]
fn slope_of_output(a: f32, c: f32) -> f32 {
    if c == 0.0 {
        return if a > 0.0 { 1.0 } else { 0.0 };
    }
    (a.max(0.0) / c).sqrt().min(1.0)
}

/// d slope / d z: `1 / 2c` inside the bend, zero elsewhere.
#[inline(always)]
fn slope_derivative(z: f32, c: f32) -> f32 {
    if z > -c && z < c {
        0.5 / c
    } else {
        0.0
    }
}

/// d y / d input of a one-hidden-layer head: the first layer's rows (`w1`, `H` rows of
/// `I`) weighted by `g`, each hidden unit's d y / d (pre-activation).
#[inline(always)]
fn input_gradient_by_rows<const I: usize, const H: usize>(w1: &[f32], g: &[f32; H]) -> [f32; I] {
    let mut d = [0f32; I];
    for (o, &go) in g.iter().enumerate() {
        let row: &[f32; I] = w1[o * I..(o + 1) * I].try_into().expect("I weights per row");
        for i in 0..I {
            d[i] += go * row[i];
        }
    }
    d
}

/// [`input_gradient_by_rows`] in two partial sums over alternate hidden units, so the
/// query's backward pass is two independent chains of multiply-adds, each half as long.
#[inline(always)]
fn input_gradient_by_rows_split<const I: usize, const H: usize>(w1: &[f32], g: &[f32; H]) -> [f32; I] {
    let (mut d0, mut d1) = ([0f32; I], [0f32; I]);
    let (pairs, slopes) = (w1[..I * H].chunks_exact(2 * I), g.chunks_exact(2));
    if let [go] = slopes.remainder() {
        for (d, w) in d0.iter_mut().zip(pairs.remainder()) {
            *d += go * w;
        }
    }
    for (rows, go) in pairs.zip(slopes) {
        for i in 0..I {
            d0[i] += go[0] * rows[i];
            d1[i] += go[1] * rows[I + i];
        }
    }
    let mut sum = [0f32; I];
    for i in 0..I {
        sum[i] = d0[i] + d1[i];
    }
    sum
}

#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent accumulators over exact chunks let the compiler keep vector
    // registers busy without bounds checks.
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for lane in 0..8 {
            acc[lane] += x[lane] * y[lane];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += alpha * xi;
    }
}

/// Buffers for batched training of one [`Mlp`] on batches of up to `rows` inputs.
pub struct BatchScratch {
    rows: usize,
    /// Post-activation output of each layer, `rows x width`.
    acts: Vec<Vec<f32>>,
    delta: Vec<f32>,
    delta_below: Vec<f32>,
}

impl BatchScratch {
    pub fn new(mlp: &Mlp, rows: usize) -> Self {
        let widest = *mlp.sizes.iter().max().unwrap_or(&1);
        Self {
            rows,
            acts: mlp.sizes[1..].iter().map(|&w| vec![0.0; rows * w]).collect(),
            delta: vec![0.0; rows * widest],
            delta_below: vec![0.0; rows * widest],
        }
    }

    /// The network's outputs of the last [`Mlp::forward_batch`].
    pub fn outputs(&self, rows: usize) -> &[f32] {
        &self.acts[self.acts.len() - 1][..rows]
    }
}

/// `c (m x n) = a (m x k) * b (k x n) + beta * c`, with explicit strides.
#[allow(clippy::too_many_arguments)]
fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_strides: (isize, isize),
    b: &[f32],
    b_strides: (isize, isize),
    beta: f32,
    c: &mut [f32],
) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    // SAFETY: the asserts above bound every element sgemm touches for these
    // strides (a, b, c are dense row- or column-major views of those sizes).
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            a_strides.0,
            a_strides.1,
            b.as_ptr(),
            b_strides.0,
            b_strides.1,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

impl Mlp {
    /// Forward pass of `rows` inputs (`rows x sizes[0]`, row-major) into `scratch`.
    pub fn forward_batch(&self, input: &[f32], rows: usize, scratch: &mut BatchScratch) {
        assert!(rows <= scratch.rows);
        let layers = self.layers();
        for l in 0..layers {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let (w_at, b_at) = self.offsets(l);
            let (below, here) = scratch.acts.split_at_mut(l);
            let x: &[f32] = if l == 0 { input } else { &below[l - 1] };
            let out = &mut here[0];
            // out = x * W^T: W is [out, in] row-major, so W^T has strides (1, in).
            gemm(rows, n_in, n_out, x, (n_in as isize, 1), &self.params[w_at..b_at], (1, n_in as isize), 0.0, out);
            let bias = &self.params[b_at..b_at + n_out];
            for r in 0..rows {
                let row = &mut out[r * n_out..(r + 1) * n_out];
                for (v, b) in row.iter_mut().zip(bias) {
                    *v += b;
                    if l + 1 < layers {
                        *v = activate(*v, self.smoothing).0;
                    }
                }
            }
        }
    }

    /// Backward pass after [`Self::forward_batch`]: adds d loss / d params to `grads`
    /// (same layout as [`Self::params`]) and, if asked, writes d loss / d input.
    pub fn backward_batch(
        &self,
        input: &[f32],
        rows: usize,
        d_output: &[f32],
        scratch: &mut BatchScratch,
        grads: &mut [f32],
        d_input: Option<&mut [f32]>,
    ) {
        let layers = self.layers();
        scratch.delta[..rows].copy_from_slice(&d_output[..rows]);
        let mut d_input = d_input;
        for l in (0..layers).rev() {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let (w_at, b_at) = self.offsets(l);
            let x: &[f32] = if l == 0 { input } else { &scratch.acts[l - 1] };
            let delta = &scratch.delta[..rows * n_out];
            // dW += delta^T (out x rows) * x (rows x in).
            gemm(n_out, rows, n_in, delta, (1, n_out as isize), x, (n_in as isize, 1), 1.0, &mut grads[w_at..b_at]);
            let db = &mut grads[b_at..b_at + n_out];
            for r in 0..rows {
                for (g, d) in db.iter_mut().zip(&delta[r * n_out..(r + 1) * n_out]) {
                    *g += d;
                }
            }
            if l == 0 && d_input.is_none() {
                break;
            }
            // d x = delta (rows x out) * W (out x in).
            let below = &mut scratch.delta_below[..rows * n_in];
            gemm(
                rows,
                n_out,
                n_in,
                delta,
                (n_out as isize, 1),
                &self.params[w_at..b_at],
                (n_in as isize, 1),
                0.0,
                below,
            );
            if l == 0 {
                if let Some(d) = d_input.take() {
                    d[..rows * n_in].copy_from_slice(below);
                }
                break;
            }
            let act = &scratch.acts[l - 1];
            for (d, a) in below.iter_mut().zip(act) {
                *d *= slope_of_output(*a, self.smoothing);
            }
            std::mem::swap(&mut scratch.delta, &mut scratch.delta_below);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The plain ReLU, and one smoothed widely enough that many units sit in its bend.
    const SMOOTHINGS: [f32; 2] = [0.0, 0.5];

    fn net(smoothing: f32) -> Mlp {
        let mut m = Mlp::new(5, 16, 2).with_smoothing(smoothing);
        m.initialise(&mut rand_chacha::ChaCha8Rng::seed_from_u64(9));
        m
    }

    #[test]
    fn the_smoothed_relu_is_the_relu_outside_its_bend_and_its_slope_is_continuous() {
        let c = 0.5;
        for z in [-3.0f32, -0.51, 0.51, 2.0] {
            assert_eq!(activate(z, c), activate(z, 0.0), "z = {z}");
        }
        // At the bend's ends value and slope meet the straight pieces.
        assert_eq!(activate(-c, c), (0.0, 0.0));
        let (a, s) = activate(c - 1e-6, c);
        assert!((a - c).abs() < 1e-5 && (s - 1.0).abs() < 1e-5, "{a} {s}");
        // Inside: the slope is the value's derivative, and it can be read back from the value.
        for z in [-0.4f32, -0.1, 0.0, 0.2, 0.45] {
            let (a, s) = activate(z, c);
            let fd = (activate(z + 1e-3, c).0 - activate(z - 1e-3, c).0) / 2e-3;
            assert!((fd - s).abs() < 1e-3, "z = {z}: {fd} vs {s}");
            assert!((slope_of_output(a, c) - s).abs() < 1e-5, "z = {z}");
            let curvature = (activate(z + 1e-3, c).1 - activate(z - 1e-3, c).1) / 2e-3;
            assert!((curvature - slope_derivative(z, c)).abs() < 1e-2, "z = {z}");
        }
    }

    #[test]
    fn a_smoothed_head_has_a_continuous_input_gradient_where_a_plain_one_jumps() {
        // One hidden unit switching on at x = 0: the plain ReLU's gradient steps from 0
        // to w1 w2 there, the smoothed one's passes through continuously.
        let mut m = Mlp::new(1, 1, 1);
        m.params.copy_from_slice(&[2.0, 0.0, 3.0, 0.0]);
        let jump = |m: &Mlp| {
            let (mut below, mut above) = ([0f32], [0f32]);
            m.eval_with_input_gradient(&[-1e-4], &mut below);
            m.eval_with_input_gradient(&[1e-4], &mut above);
            (above[0] - below[0]).abs()
        };
        assert!((jump(&m) - 6.0).abs() < 1e-6, "{}", jump(&m));
        // Smoothed, it changes only by the bend's curvature over the 2e-4 step: 6 x 4e-4.
        assert!(jump(&m.clone().with_smoothing(0.5)) < 3e-3, "{}", jump(&m.with_smoothing(0.5)));
    }

    #[test]
    fn the_constant_size_head_answers_what_the_general_path_does() {
        for smoothing in SMOOTHINGS {
            let mut m = Mlp::new(32, 16, 1).with_smoothing(smoothing);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
            m.initialise(&mut rng);
            for _ in 0..50 {
                let x: [f32; 32] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                let (mut g_fixed, mut g_general) = ([0f32; 32], [0f32; 32]);
                let y_fixed = m.eval_one_hidden::<32, 16>(&x, &mut g_fixed);
                let y_general = m.eval_with_input_gradient(&x, &mut g_general);
                assert!((y_fixed - y_general).abs() <= 1e-5 * (1.0 + y_general.abs()), "{y_fixed} vs {y_general}");
                for (a, b) in g_fixed.iter().zip(&g_general) {
                    assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn the_input_major_forward_answers_what_the_constant_size_head_does() {
        // The default head, and one whose inputs and hidden units do not fill the
        // forward pass's four and the backward pass's two partial sums.
        the_input_major_forward_answers_what_the_constant_size_head_does_with::<32, 16>();
        the_input_major_forward_answers_what_the_constant_size_head_does_with::<30, 15>();
    }

    fn the_input_major_forward_answers_what_the_constant_size_head_does_with<const I: usize, const H: usize>() {
        for smoothing in SMOOTHINGS {
            let mut m = Mlp::new(I, H, 1).with_smoothing(smoothing);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
            m.initialise(&mut rng);
            let by_input = m.first_layer_by_input::<I, H>();
            for _ in 0..50 {
                let x: [f32; I] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                let (mut g_rows, mut g_columns) = ([0f32; I], [0f32; I]);
                let y_rows = m.eval_one_hidden::<I, H>(&x, &mut g_rows);
                let y_columns = m.eval_one_hidden_by_input::<I, H>(&by_input, &x, &mut g_columns);
                assert!((y_rows - y_columns).abs() <= 1e-5 * (1.0 + y_rows.abs()), "{y_rows} vs {y_columns}");
                for (a, b) in g_rows.iter().zip(&g_columns) {
                    assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
                }
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_avx2_head_answers_what_the_constant_size_head_does() {
        if !(std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")) {
            return;
        }
        for smoothing in SMOOTHINGS {
            let mut m = Mlp::new(32, 16, 1).with_smoothing(smoothing);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            m.initialise(&mut rng);
            let by_input = m.first_layer_by_input::<32, 16>();
            let mut active = 0;
            for _ in 0..50 {
                let x: [f32; 32] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                let (mut g_rows, mut g_avx2) = ([0f32; 32], [0f32; 32]);
                let y_rows = m.eval_one_hidden::<32, 16>(&x, &mut g_rows);
                // SAFETY: the CPU has just been seen to support AVX2 and FMA.
                let y_avx2 = unsafe { m.eval_32_16_avx2(&by_input, &x, &mut g_avx2) };
                assert!((y_rows - y_avx2).abs() <= 1e-5 * (1.0 + y_rows.abs()), "{y_rows} vs {y_avx2}");
                for (a, b) in g_rows.iter().zip(&g_avx2) {
                    assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "{a} vs {b}");
                }
                active += usize::from(g_rows.iter().any(|v| *v != 0.0));
            }
            assert!(active > 40, "the test head must be active: {active} of 50");
        }
    }

    #[test]
    fn the_input_gradient_matches_finite_differences() {
        for smoothing in SMOOTHINGS {
            let m = net(smoothing);
            let x = [0.3f32, -0.2, 0.5, 0.1, -0.7];
            let mut g = [0.0; 5];
            let y = m.eval_with_input_gradient(&x, &mut g);
            for i in 0..5 {
                let (mut hi, mut lo) = (x, x);
                hi[i] += 1e-3;
                lo[i] -= 1e-3;
                let mut scratch = [0.0; 5];
                let fd = (m.eval_with_input_gradient(&hi, &mut scratch)
                    - m.eval_with_input_gradient(&lo, &mut scratch))
                    / 2e-3;
                assert!((fd - g[i]).abs() < 1e-3, "input {i}: {fd} vs {}", g[i]);
            }
            assert!(y.is_finite());
        }
    }

    #[test]
    fn the_input_gradients_backward_pass_matches_finite_differences() {
        // L = q . d y / d input, through every parameter and input.
        for smoothing in SMOOTHINGS {
            let mut m = Mlp::new(5, 16, 1).with_smoothing(smoothing);
            m.initialise(&mut rand_chacha::ChaCha8Rng::seed_from_u64(11));
            let x = [0.3f32, -0.2, 0.5, 0.1, -0.7];
            let q = [0.9f32, -0.4, 0.2, 0.7, -1.1];
            let loss = |m: &Mlp, x: &[f32; 5]| {
                let mut g = [0f32; 5];
                m.eval_with_input_gradient(x, &mut g);
                g.iter().zip(&q).map(|(g, q)| (g * q) as f64).sum::<f64>()
            };
            let (mut d_params, mut d_input) = (vec![0f32; m.params.len()], [0f32; 5]);
            m.backward_input_gradient(&x, &q, &mut d_params, &mut d_input);
            let h = 1e-3;
            for (p, &g) in d_params.iter().enumerate() {
                let (mut plus, mut minus) = (m.clone(), m.clone());
                plus.params[p] += h;
                minus.params[p] -= h;
                let fd = (loss(&plus, &x) - loss(&minus, &x)) / (2.0 * h as f64);
                let g = g as f64;
                assert!((fd - g).abs() < 1e-3 + 1e-2 * fd.abs(), "smoothing {smoothing}, param {p}: {fd} vs {g}");
            }
            for i in 0..5 {
                let (mut plus, mut minus) = (x, x);
                plus[i] += h;
                minus[i] -= h;
                let fd = (loss(&m, &plus) - loss(&m, &minus)) / (2.0 * h as f64);
                let g = d_input[i] as f64;
                assert!((fd - g).abs() < 1e-3 + 1e-2 * fd.abs(), "smoothing {smoothing}, input {i}: {fd} vs {g}");
            }
            // A plain ReLU's input gradient is constant between switches; a smoothed one's is not.
            let curved = d_input.iter().any(|d| d.abs() > 1e-2);
            assert_eq!(curved, smoothing > 0.0, "{d_input:?}");
        }
    }

    #[test]
    fn batched_and_per_point_passes_agree() {
        for smoothing in SMOOTHINGS {
            let m = net(smoothing);
            let rows = 7;
            let input: Vec<f32> = (0..rows * 5).map(|i| ((i * 37) % 11) as f32 / 5.0 - 1.0).collect();
            let mut scratch = BatchScratch::new(&m, rows);
            m.forward_batch(&input, rows, &mut scratch);
            let ones = vec![1.0; rows];
            let mut grads = vec![0.0; m.params.len()];
            let mut d_input = vec![0.0; rows * 5];
            m.backward_batch(&input, rows, &ones, &mut scratch, &mut grads, Some(&mut d_input));
            for r in 0..rows {
                let mut g = [0.0; 5];
                let y = m.eval_with_input_gradient(&input[r * 5..(r + 1) * 5], &mut g);
                assert!((y - scratch.outputs(rows)[r]).abs() < 1e-5);
                for i in 0..5 {
                    assert!((g[i] - d_input[r * 5 + i]).abs() < 1e-5);
                }
            }
            // The parameter gradient of the summed output, against a finite difference.
            for &p in &[0usize, 40, 100, m.params.len() - 1] {
                let mut plus = m.clone();
                plus.params[p] += 1e-2;
                let mut minus = m.clone();
                minus.params[p] -= 1e-2;
                let total = |net: &Mlp| {
                    let mut s = BatchScratch::new(net, rows);
                    net.forward_batch(&input, rows, &mut s);
                    s.outputs(rows).iter().map(|&v| v as f64).sum::<f64>()
                };
                let fd = (total(&plus) - total(&minus)) / 2e-2;
                assert!((fd - grads[p] as f64).abs() < 1e-2 * (1.0 + fd.abs()), "param {p}: {fd} vs {}", grads[p]);
            }
        }
    }
}
