//! Agreement with PyTorch: the committed fixture (made by `fixtures/make_fixture.py` with
//! `torch.nn.Linear` and `torch.nn.LSTMCell`, float64) gives the same outputs, loss and
//! gradient of every parameter tensor as the hand-written forward and backward pass.

use confmerge_predict::network::{forward_backward_chunk, Chunk, Layout, Workspace, INPUT};
use serde_json::Value;

fn flat3(v: &Value) -> Vec<Vec<Vec<f64>>> {
    serde_json::from_value(v.clone()).unwrap()
}

#[test]
fn forward_and_backward_match_pytorch() {
    let text = include_str!("fixtures/torch_reference.json");
    let f: Value = serde_json::from_str(text).unwrap();
    let l_count = f["num_candidates"].as_u64().unwrap() as usize;
    let (steps, lanes) = (
        f["steps"].as_u64().unwrap() as usize,
        f["lanes"].as_u64().unwrap() as usize,
    );
    let layout = Layout::new(l_count);
    let mut params = vec![f64::NAN; layout.total];
    for spec in layout.tensors() {
        let values: Vec<f64> =
            serde_json::from_value(f["params"][&spec.name].clone()).unwrap_or_else(|_| panic!("{} missing", spec.name));
        assert_eq!(values.len(), spec.rows * spec.cols, "{}", spec.name);
        params[spec.offset..spec.offset + values.len()].copy_from_slice(&values);
    }
    assert!(
        params.iter().all(|p| p.is_finite()),
        "every parameter is set by the fixture"
    );
    // torch (T, B, features) -> ours [t][feature][lane].
    let to_ours = |v: &Vec<Vec<Vec<f64>>>, dim: usize| -> Vec<f64> {
        let mut out = vec![0.0; steps * dim * lanes];
        for t in 0..steps {
            for b in 0..lanes {
                for k in 0..dim {
                    out[(t * dim + k) * lanes + b] = v[t][b][k];
                }
            }
        }
        out
    };
    let chunk = Chunk::from_lane_major(
        lanes,
        steps,
        l_count,
        &to_ours(&flat3(&f["x"]), INPUT),
        &to_ours(&flat3(&f["target"]), l_count),
        &to_ours(&flat3(&f["mask"]), l_count),
    );
    let count = chunk.num_targets();
    let mut ws = Workspace::default();
    let mut grad = vec![0.0; layout.total];
    let sse = forward_backward_chunk(&params, &layout, &chunk, &mut ws, &mut grad, 1.0 / count);
    let rel = |a: f64, b: f64| (a - b).abs() / (1e-12 + a.abs().max(b.abs()));
    let loss = f["loss"].as_f64().unwrap();
    assert!(rel(sse / count, loss) < 1e-10, "loss {} vs torch {loss}", sse / count);
    let outputs = to_ours(&flat3(&f["outputs"]), l_count);
    for t in 0..steps {
        for l in 0..l_count {
            for lane in 0..lanes {
                let (a, b) = (
                    ws.output(lane, t, l).max(0.0),
                    outputs[(t * l_count + l) * lanes + lane],
                );
                assert!(
                    (a - b).abs() < 1e-10 * (1.0 + b.abs()),
                    "output t {t} l {l} lane {lane}: {a} vs {b}"
                );
            }
        }
    }
    for spec in layout.tensors() {
        let expected: Vec<f64> = serde_json::from_value(f["grads"][&spec.name].clone()).unwrap();
        for (i, &e) in expected.iter().enumerate() {
            let g = grad[spec.offset + i];
            assert!(
                rel(g, e) < 1e-5 || (g - e).abs() < 1e-12,
                "{}[{i}]: {g} vs torch {e}",
                spec.name
            );
        }
    }
}
