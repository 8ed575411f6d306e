//! Finite-difference check of the hand-written backward pass, for every parameter tensor.

use confmerge_predict::network::{
    forward_backward_chunk, forward_backward_chunk_portable, forward_chunk, init_params, Chunk, Layout, Workspace,
    INPUT,
};

/// Lane-major arrays `[t][feature][lane]` of a random chunk.
struct LaneMajor {
    lanes: usize,
    steps: usize,
    l_count: usize,
    x: Vec<f64>,
    target: Vec<f64>,
    mask: Vec<f64>,
}

impl LaneMajor {
    fn random(lanes: usize, steps: usize, l_count: usize, seed: u64) -> Self {
        let mut rng = confmerge_env::EpisodeRng::new(seed, 9);
        let mut c = Self {
            lanes,
            steps,
            l_count,
            x: (0..steps * INPUT * lanes).map(|_| rng.normal()).collect(),
            target: (0..steps * l_count * lanes).map(|_| rng.range(0.0, 2.0)).collect(),
            mask: (0..steps * l_count * lanes)
                .map(|_| if rng.bernoulli(0.7) { 1.0 } else { 0.0 })
                .collect(),
        };
        // The first lane ends masked for its last step, like padding.
        for l in 0..l_count {
            c.mask[((steps - 1) * l_count + l) * lanes] = 0.0;
        }
        c
    }

    fn chunk(&self) -> Chunk<f64> {
        Chunk::from_lane_major(self.lanes, self.steps, self.l_count, &self.x, &self.target, &self.mask)
    }

    /// The one-lane chunk of lane `lane`.
    fn lane(&self, lane: usize) -> Chunk<f64> {
        let pick =
            |v: &[f64], dim: usize| -> Vec<f64> { (0..self.steps * dim).map(|k| v[k * self.lanes + lane]).collect() };
        Chunk::from_lane_major(
            1,
            self.steps,
            self.l_count,
            &pick(&self.x, INPUT),
            &pick(&self.target, self.l_count),
            &pick(&self.mask, self.l_count),
        )
    }
}

#[test]
fn backward_matches_central_differences_for_every_tensor() {
    let l_count = 3;
    let layout = Layout::new(l_count);
    let mut rng = confmerge_env::EpisodeRng::new(1, 0);
    let params32 = init_params(&layout, || rng.uniform());
    // Positive head biases keep the final ReLUs active so that every head gets a gradient.
    let mut params: Vec<f64> = params32.iter().map(|&v| v as f64).collect();
    for l in 0..l_count {
        params[layout.head(l).3] = 0.5;
        for m in 0..8 {
            params[layout.head(l).1 + m] = 0.3;
        }
    }
    let chunk = LaneMajor::random(10, 7, l_count, 3).chunk();
    let mut ws = Workspace::default();
    let mut grad = vec![0.0; layout.total];
    forward_backward_chunk(&params, &layout, &chunk, &mut ws, &mut grad, 1.0);
    // Central differences at two step sizes: a ReLU kink inside one interval spoils that
    // estimate but rarely both, while a wrong derivative disagrees with both.
    let mut central = |i: usize, h: f64| {
        let mut p = params.clone();
        p[i] += h;
        let up = forward_chunk(&p, &layout, &chunk, &mut ws);
        p[i] -= 2.0 * h;
        let down = forward_chunk(&p, &layout, &chunk, &mut ws);
        (up - down) / (2.0 * h)
    };
    for spec in layout.tensors() {
        let mut worst: f64 = 0.0;
        for i in spec.offset..spec.offset + spec.rows * spec.cols {
            let err = [1e-5, 1e-6]
                .map(|h| {
                    let numeric = central(i, h);
                    let scale = numeric.abs().max(grad[i].abs());
                    if scale > 1e-7 {
                        (numeric - grad[i]).abs() / (1e-6 + scale)
                    } else {
                        0.0
                    }
                })
                .into_iter()
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(err);
        }
        assert!(worst < 1e-4, "{}: worst relative error {worst:e}", spec.name);
    }
    assert!(grad.iter().any(|&g| g != 0.0));
}

#[test]
fn chunk_gradient_is_the_sum_of_lane_gradients() {
    // Lanes are independent: the gradient of a chunk (two blocks, the second partial) equals the
    // sum over one-lane chunks.
    let l_count = 2;
    let layout = Layout::new(l_count);
    let mut rng = confmerge_env::EpisodeRng::new(2, 0);
    let params: Vec<f64> = init_params(&layout, || rng.uniform())
        .iter()
        .map(|&v| v as f64)
        .collect();
    let arrays = LaneMajor::random(11, 4, l_count, 5);
    let chunk = arrays.chunk();
    let mut ws = Workspace::default();
    let mut full = vec![0.0; layout.total];
    forward_backward_chunk(&params, &layout, &chunk, &mut ws, &mut full, 1.0);
    let mut summed = vec![0.0; layout.total];
    for lane in 0..arrays.lanes {
        forward_backward_chunk(
            &params,
            &layout,
            &arrays.lane(lane),
            &mut Workspace::default(),
            &mut summed,
            1.0,
        );
    }
    for (a, b) in full.iter().zip(&summed) {
        assert!((a - b).abs() < 1e-10 * (1.0 + a.abs()));
    }
}

#[test]
fn every_code_path_gives_the_same_bits() {
    // The run-time dispatched path (AVX2 where the CPU has it) and the portable path do the same
    // IEEE operations lane by lane, so a model trains identically on any x86-64 machine. Without
    // AVX2 both are the portable path and the comparison proves nothing: say so.
    #[cfg(target_arch = "x86_64")]
    let fast = std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    let fast = false;
    if !fast {
        eprintln!("skipped: this CPU has no AVX2, so the dispatched path is the portable one");
        return;
    }
    let l_count = 10;
    let layout = Layout::new(l_count);
    let mut rng = confmerge_env::EpisodeRng::new(4, 0);
    let params = init_params(&layout, || rng.uniform());
    let a = LaneMajor::random(21, 30, l_count, 7);
    let narrow = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let chunk = Chunk::from_lane_major(
        a.lanes,
        a.steps,
        l_count,
        &narrow(&a.x),
        &narrow(&a.target),
        &narrow(&a.mask),
    );
    let (mut dispatched, mut portable) = (vec![0.0f32; layout.total], vec![0.0f32; layout.total]);
    let sse_d = forward_backward_chunk(
        &params,
        &layout,
        &chunk,
        &mut Workspace::default(),
        &mut dispatched,
        0.01,
    );
    let sse_p =
        forward_backward_chunk_portable(&params, &layout, &chunk, &mut Workspace::default(), &mut portable, 0.01);
    assert_eq!(sse_d.to_bits(), sse_p.to_bits());
    assert!(dispatched
        .iter()
        .zip(&portable)
        .all(|(d, p)| d.to_bits() == p.to_bits()));
    assert!(dispatched.iter().any(|&g| g != 0.0));
}
