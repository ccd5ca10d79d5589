//! Whole-network tests: shapes, determinism, permutation behaviour, iteration count, gradients
//! (every parameter reached; finite differences in f64), weights round trip and strict loading.

use crate::blocks::points_tensor;
use crate::net::{PointWiseOptimLayer, sinkhorn};
use crate::weights::{
    ModelError, load_scene_flow, load_scene_flow_bytes, save_weights, seeded_init, trainable_vars,
};
use crate::{Mode, RcpConfig, RcpFlowEstimator, SceneFlowNet};
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

fn scene(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let c = (i % 5) as f32 * 1.5 - 3.0;
            [
                c + r.random_range(-0.7..0.7),
                r.random_range(-1.0..1.0),
                6.0 + c + r.random_range(-0.7..0.7),
            ]
        })
        .collect()
}

fn moved(p: &[[f32; 3]], d: [f32; 3]) -> Vec<[f32; 3]> {
    p.iter()
        .map(|q| [q[0] + d[0], q[1] + d[1], q[2] + d[2]])
        .collect()
}

fn net(dtype: DType, cfg: &RcpConfig, seed: u64) -> Result<(SceneFlowNet, VarMap)> {
    let vm = VarMap::new();
    let net = SceneFlowNet::new(VarBuilder::from_varmap(&vm, dtype, &Device::Cpu), cfg)?;
    seeded_init(&vm, seed)?;
    Ok((net, vm))
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

#[test]
fn attention_weights_sum_to_one_per_channel() -> Result<()> {
    let dev = Device::Cpu;
    let mut r = ChaCha8Rng::seed_from_u64(3);
    let g1 = Tensor::from_vec(
        (0..5 * 8)
            .map(|_| r.random_range(-2f32..2.0))
            .collect::<Vec<_>>(),
        (5, 8),
        &dev,
    )?;
    let g2 = Tensor::from_vec(
        (0..5 * 6 * 8)
            .map(|_| r.random_range(-2f32..2.0))
            .collect::<Vec<_>>(),
        (5, 6, 8),
        &dev,
    )?;
    let (score, cost) = PointWiseOptimLayer::attention(&g1, &g2)?;
    let sums = score.sum(1)?.flatten_all()?.to_vec1::<f32>()?;
    assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5), "{sums:?}");
    // hand check of one entry: softmax over neighbours of q*k/sqrt(C), cost = sum score (q-k)^2
    let q = g1.get(2)?.get(3)?.to_scalar::<f32>()?;
    let ks: Vec<f32> = (0..6)
        .map(|j| {
            g2.get(2)
                .unwrap()
                .get(j)
                .unwrap()
                .get(3)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        })
        .collect();
    let e: Vec<f32> = ks.iter().map(|k| (q * k / 8f32.sqrt()).exp()).collect();
    let z: f32 = e.iter().sum();
    let want: f32 = ks
        .iter()
        .zip(&e)
        .map(|(k, e)| e / z * (q - k).powi(2))
        .sum();
    assert!((cost.get(2)?.get(3)?.to_scalar::<f32>()? - want).abs() < 1e-4);
    Ok(())
}

#[test]
fn fused_attention_and_offset_match_the_candle_ops() -> Result<()> {
    let dev = Device::Cpu;
    let mut r = ChaCha8Rng::seed_from_u64(5);
    let (n, nt, k, c) = (50usize, 40usize, 6usize, 16usize);
    let mut rand_t = |len: usize, shape: (usize, usize)| {
        Tensor::from_vec(
            (0..len)
                .map(|_| r.random_range(-2f32..2.0))
                .collect::<Vec<_>>(),
            shape,
            &dev,
        )
    };
    let g1 = rand_t(n * c, (n, c))?;
    let g2_all = rand_t(nt * c, (nt, c))?;
    let target = scene(nt, 6);
    let warped = scene(n, 7);
    let idx: Vec<u32> = (0..n * k).map(|i| ((i * 7 + i / k) % nt) as u32).collect();
    let idx_t = Tensor::from_vec(idx, n * k, &dev)?;
    let mask_v: Vec<f32> = (0..n).map(|i| if i % 9 == 4 { 0.0 } else { 1.0 }).collect();
    let mask = Tensor::from_vec(mask_v, (n, 1), &dev)?;

    let (cost, offset) =
        crate::net::attention_offset_inference(&g1, &g2_all, &idx_t, k, &mask, &target, &warped)?;
    // the differentiable path of PointWiseOptimLayer::forward_with_mode
    let g2 = g2_all.index_select(&idx_t, 0)?.reshape((n, k, c))?;
    let (score, want_cost) = PointWiseOptimLayer::attention(&g1, &g2)?;
    let q = points_tensor(&target, DType::F32)?
        .index_select(&idx_t, 0)?
        .reshape((n, k, 3))?;
    let w = score.mean(2)?.broadcast_mul(&mask)?;
    let want_offset = q
        .broadcast_sub(&points_tensor(&warped, DType::F32)?.unsqueeze(1)?)?
        .broadcast_mul(&w.unsqueeze(2)?)?
        .sum(1)?;
    assert!(max_abs_diff(&cost, &want_cost) < 1e-5, "cost");
    assert!(max_abs_diff(&offset, &want_offset) < 1e-5, "offset");
    // a masked point has no offset
    let off = offset.to_vec2::<f32>()?;
    assert_eq!(off[4], [0.0; 3]);
    assert!(off[3].iter().any(|v| *v != 0.0));
    Ok(())
}

#[test]
fn sinkhorn_marginals() -> Result<()> {
    let dev = Device::Cpu;
    let mut r = ChaCha8Rng::seed_from_u64(4);
    let (n, m) = (7, 9);
    let k = Tensor::from_vec(
        (0..n * m)
            .map(|_| r.random_range(0.05f64..1.0))
            .collect::<Vec<_>>(),
        (n, m),
        &dev,
    )?;
    let eps = Tensor::new(&[0.03f64], &dev)?;
    // gamma >> eps: power -> 1, the balanced case: rows sum to 1/n, columns to 1/m
    let gamma = Tensor::new(&[1e9f64], &dev)?;
    let t = sinkhorn(&k, &eps, &gamma, 200)?;
    for s in t.sum(1)?.to_vec1::<f64>()? {
        assert!((s - 1.0 / n as f64).abs() < 1e-6, "row {s}");
    }
    for s in t.sum(0)?.to_vec1::<f64>()? {
        assert!((s - 1.0 / m as f64).abs() < 1e-6, "col {s}");
    }
    // zero iterations: the kernel itself (the released default)
    assert_eq!(
        sinkhorn(&k, &eps, &gamma, 0)?.to_vec2::<f64>()?,
        k.to_vec2::<f64>()?
    );
    // gamma = 0: power 0, the plan stays the kernel
    let t0 = sinkhorn(&k, &eps, &Tensor::new(&[0f64], &dev)?, 5)?;
    assert!(max_abs_diff(&t0, &k) < 1e-12);
    Ok(())
}

#[test]
fn forward_shapes_iterations_and_determinism() -> Result<()> {
    let (net, _vm) = net(DType::F32, &RcpConfig::default(), 1)?;
    let src = scene(300, 1);
    let tgt = moved(&scene(260, 2), [0.2, 0.0, 0.4]);
    let (s, t) = (
        points_tensor(&src, DType::F32)?,
        points_tensor(&tgt, DType::F32)?,
    );
    let a = net.forward(&s, &t, 3, Mode::Eval)?;
    assert_eq!(a.len(), 4);
    for p in &a {
        assert_eq!(p.dims(), &[300, 3]);
        assert!(
            p.flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .all(|v| v.is_finite())
        );
    }
    // every iteration changes the flow
    for w in a.windows(2) {
        assert!(max_abs_diff(&w[0], &w[1]) > 1e-6);
    }
    // determinism: bit-identical on a second run, and the prefix of a longer run is the same
    let b = net.forward(&s, &t, 5, Mode::Eval)?;
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            x.flatten_all()?.to_vec1::<f32>()?,
            y.flatten_all()?.to_vec1::<f32>()?
        );
    }
    assert_eq!(net.forward(&s, &t, 0, Mode::Eval)?.len(), 1);
    // input errors
    assert!(net.forward(&s, &t, 33, Mode::Eval).is_err());
    let small = points_tensor(&scene(10, 3), DType::F32)?;
    let e = net
        .forward(&small, &t, 1, Mode::Eval)
        .unwrap_err()
        .to_string();
    assert!(e.contains("10 points"), "{e}");
    let mut bad = src.clone();
    bad[5][1] = f32::NAN;
    let e = net
        .forward(&points_tensor(&bad, DType::F32)?, &t, 1, Mode::Eval)
        .unwrap_err()
        .to_string();
    assert!(e.contains("point 5"), "{e}");
    Ok(())
}

#[test]
fn shuffling_the_target_does_not_change_the_flow() -> Result<()> {
    let (net, _vm) = net(DType::F32, &RcpConfig::default(), 2)?;
    let src = scene(512, 5);
    let tgt = moved(&scene(480, 6), [0.3, 0.05, 0.2]);
    let mut shuffled = tgt.clone();
    let mut r = ChaCha8Rng::seed_from_u64(9);
    for i in (1..shuffled.len()).rev() {
        shuffled.swap(i, r.random_range(0..=i));
    }
    let s = points_tensor(&src, DType::F32)?;
    let a = net.forward(&s, &points_tensor(&tgt, DType::F32)?, 2, Mode::Eval)?;
    let b = net.forward(&s, &points_tensor(&shuffled, DType::F32)?, 2, Mode::Eval)?;
    for (x, y) in a.iter().zip(&b) {
        let d = max_abs_diff(x, y);
        assert!(d < 1e-4, "flow changed by {d}");
    }
    Ok(())
}

#[test]
fn every_parameter_receives_a_gradient() -> Result<()> {
    // Sinkhorn on so that its mass parameter is used too.
    let cfg = RcpConfig {
        sinkhorn_iterations: 2,
        ..RcpConfig::default()
    };
    let (net, vm) = net(DType::F32, &cfg, 3)?;
    let s = points_tensor(&scene(256, 7), DType::F32)?;
    let t = points_tensor(&moved(&scene(256, 8), [0.1, 0.0, 0.3]), DType::F32)?;
    let preds = net.forward(&s, &t, 2, Mode::Train)?;
    let mut loss = Tensor::zeros((), DType::F32, &Device::Cpu)?;
    for p in &preds {
        loss = (loss + p.abs()?.mean_all()?)?;
    }
    let grads = loss.backward()?;
    let data = vm.data().lock().unwrap();
    let mut missing = Vec::new();
    for (name, var) in data.iter() {
        if name.ends_with("running_mean") || name.ends_with("running_var") {
            continue;
        }
        match grads.get(var.as_tensor()) {
            None => missing.push(name.clone()),
            Some(g) => {
                let a = g.abs()?.sum_all()?.to_scalar::<f32>()?;
                if !(a > 0.0 && a.is_finite()) {
                    missing.push(format!("{name} (|g| = {a})"));
                }
            }
        }
    }
    assert!(missing.is_empty(), "no gradient for {missing:?}");
    let expected = data.iter().filter(|(n, _)| !n.contains("running_")).count();
    drop(data);
    assert_eq!(trainable_vars(&vm).len(), expected);
    Ok(())
}

#[test]
fn train_mode_updates_running_statistics_and_eval_uses_them() -> Result<()> {
    let (net, vm) = net(DType::F32, &RcpConfig::default(), 4)?;
    let s = points_tensor(&scene(128, 1), DType::F32)?;
    let t = points_tensor(&scene(128, 2), DType::F32)?;
    let name = "feature_extraction.sa1.mlp_bns.0.running_mean";
    let before = vm.data().lock().unwrap()[name]
        .as_tensor()
        .to_vec1::<f32>()?;
    let e1 = net.forward(&s, &t, 0, Mode::Eval)?;
    assert_eq!(
        before,
        vm.data().lock().unwrap()[name]
            .as_tensor()
            .to_vec1::<f32>()?
    );
    net.forward(&s, &t, 0, Mode::Train)?;
    let after = vm.data().lock().unwrap()[name]
        .as_tensor()
        .to_vec1::<f32>()?;
    assert_ne!(before, after);
    let e2 = net.forward(&s, &t, 0, Mode::Eval)?;
    assert!(max_abs_diff(&e1[0], &e2[0]) > 0.0);
    // input statistics at inference: like Train, but the running estimates stay
    let i1 = net.forward(&s, &t, 1, Mode::EvalInputStats)?;
    assert_eq!(
        after,
        vm.data().lock().unwrap()[name]
            .as_tensor()
            .to_vec1::<f32>()?
    );
    let t1 = net.forward(&s, &t, 1, Mode::Train)?;
    assert!(max_abs_diff(&i1[1], &t1[1]) < 1e-5);
    Ok(())
}

/// Central differences of `loss` with respect to a few entries of every `stride`-th variable.
fn check_gradients(
    vm: &VarMap,
    loss: &dyn Fn() -> Result<Tensor>,
    names_filter: &dyn Fn(&str) -> bool,
) -> Result<usize> {
    let l = loss()?;
    let grads = l.backward()?;
    let vars: Vec<(String, Var)> = {
        let d = vm.data().lock().unwrap();
        let mut v: Vec<(String, Var)> = d
            .iter()
            .filter(|(n, _)| !n.contains("running_") && names_filter(n))
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let mut checked = 0;
    let h: f64 = std::env::var("RCP_FD_H")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1e-6);
    let soft = std::env::var("RCP_FD_SOFT").is_ok();
    for (name, var) in &vars {
        let g = match grads.get(var.as_tensor()) {
            Some(g) => g.flatten_all()?.to_vec1::<f64>()?,
            None => panic!("{name}: no gradient"),
        };
        let orig = var.as_tensor().flatten_all()?.to_vec1::<f64>()?;
        // two entries per variable: the first and one in the middle
        for &i in &[0, orig.len() / 2] {
            // Central differences; a kink of ReLU/max crossed inside [-h, h] spoils one step
            // size but not all, so a mismatch is retried with smaller steps.
            let fd = |h: f64| -> Result<f64> {
                let mut p = orig.clone();
                p[i] += h;
                var.set(&Tensor::from_vec(p.clone(), var.shape(), &Device::Cpu)?)?;
                let lp = loss()?.to_scalar::<f64>()?;
                p[i] -= 2.0 * h;
                var.set(&Tensor::from_vec(p, var.shape(), &Device::Cpu)?)?;
                let lm = loss()?.to_scalar::<f64>()?;
                var.set(&Tensor::from_vec(orig.clone(), var.shape(), &Device::Cpu)?)?;
                Ok((lp - lm) / (2.0 * h))
            };
            let close = |num: f64| (num - g[i]).abs() <= 1e-5 + 1e-4 * num.abs().max(g[i].abs());
            let mut nums = Vec::new();
            for h in [h, h / 10.0, h / 100.0] {
                let num = fd(h)?;
                nums.push(num);
                if close(num) {
                    break;
                }
            }
            let ok = close(*nums.last().unwrap());
            if soft {
                if !ok {
                    eprintln!(
                        "MISMATCH {name}[{i}]: autograd {} vs finite differences {nums:?}",
                        g[i]
                    );
                }
            } else {
                assert!(
                    ok,
                    "{name}[{i}]: autograd {} vs finite differences {nums:?}",
                    g[i]
                );
            }
            checked += 1;
        }
    }
    Ok(checked)
}

#[test]
fn gradient_matches_finite_differences_f64() -> Result<()> {
    let cfg = RcpConfig {
        sinkhorn_iterations: 1,
        ..RcpConfig::default()
    };
    let (net, vm) = net(DType::F64, &cfg, 5)?;
    let src = scene(96, 11);
    let tgt = moved(&scene(112, 12), [0.2, 0.0, 0.3]);
    let s = points_tensor(&src, DType::F64)?;
    let t = points_tensor(&tgt, DType::F64)?;
    let weight = Tensor::from_vec(
        (0..96 * 3)
            .map(|i| ((i * 7 % 11) as f64 - 5.0) / 5.0)
            .collect::<Vec<_>>(),
        (96, 3),
        &Device::Cpu,
    )?;
    // Initial flow: every block up to prediction 0.
    let loss0 =
        || -> Result<Tensor> { (&net.forward(&s, &t, 0, Mode::Train)?[0] * &weight)?.sum_all() };
    let n0 = check_gradients(&vm, &loss0, &|n| n.starts_with("feature_"))?;
    // One iteration with the warped positions held fixed (the network detaches them).
    let pair = net.prepare(&src, &tgt, Mode::Train)?;
    let (_, st) = net.initial_flow(&pair, Mode::Train, true)?;
    let st = st.unwrap();
    let (warped, warped_lr) = (st.warped.detach(), st.warped_lr.detach());
    let loss1 = || -> Result<Tensor> {
        let pair = net.prepare(&src, &tgt, Mode::Train)?;
        let (_, st) = net.initial_flow(&pair, Mode::Train, true)?;
        let mut st = st.unwrap();
        st.warped = warped.clone();
        st.warped_lr = warped_lr.clone();
        (net.iteration(&pair, &mut st, Mode::Train)? * &weight)?.sum_all()
    };
    let n1 = check_gradients(&vm, &loss1, &|n| !n.starts_with("feature_matching"))?;
    assert!(n0 > 100 && n1 > 100, "checked {n0} + {n1} entries");
    Ok(())
}

#[test]
fn weights_round_trip_bit_exact_and_strict_loading() -> Result<()> {
    let cfg = RcpConfig {
        sinkhorn_iterations: 3,
        ..RcpConfig::default()
    };
    let (net, vm) = net(DType::F32, &cfg, 6)?;
    // move the running statistics away from their initial values
    let s = points_tensor(&scene(200, 1), DType::F32)?;
    let t = points_tensor(&scene(200, 2), DType::F32)?;
    net.forward(&s, &t, 1, Mode::Train)?;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.safetensors");
    let extra = HashMap::from([("step".to_string(), "42".to_string())]);
    save_weights(&vm, &cfg, &path, &extra).unwrap();
    let (net2, vm2, cfg2) = load_scene_flow(&path, DType::F32).unwrap();
    assert_eq!(cfg2, cfg);
    {
        let a = vm.data().lock().unwrap();
        let b = vm2.data().lock().unwrap();
        assert_eq!(a.len(), b.len());
        for (name, v) in a.iter() {
            let x = v.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let y = b[name].as_tensor().flatten_all()?.to_vec1::<f32>()?;
            assert!(
                x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
                "{name} differs"
            );
        }
    }
    let p1 = net.forward(&s, &t, 2, Mode::Eval)?;
    let p2 = net2.forward(&s, &t, 2, Mode::Eval)?;
    assert_eq!(
        p1[2].flatten_all()?.to_vec1::<f32>()?,
        p2[2].flatten_all()?.to_vec1::<f32>()?
    );
    // the frozen estimator gives the same flow
    let est = RcpFlowEstimator::from_safetensors(&path).unwrap();
    let f = est.flow(&scene(200, 1), &scene(200, 2), 2).unwrap();
    let want = crate::blocks::tensor_points(&p1[2])?;
    assert_eq!(f, want);

    // strictness: drop one tensor, reshape another, add an unknown one
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let md = meta.metadata().clone();
    let rewrite = |skip: Option<&str>, reshape: Option<&str>, add: Option<&str>| -> Vec<u8> {
        let mut ts: Vec<(String, Tensor)> = Vec::new();
        for (name, view) in st.tensors() {
            if Some(name.as_str()) == skip {
                continue;
            }
            let vals: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let mut t = Tensor::from_vec(vals, view.shape(), &Device::Cpu).unwrap();
            if Some(name.as_str()) == reshape {
                t = t.flatten_all().unwrap();
            }
            ts.push((name, t));
        }
        if let Some(a) = add {
            ts.push((
                a.to_string(),
                Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
            ));
        }
        safetensors::serialize(ts.iter().map(|(n, t)| (n.as_str(), t)), md.clone()).unwrap()
    };
    let victim = "gru.gru_layers.2.mlp_convs.0.weight";
    match load_scene_flow_bytes(&rewrite(Some(victim), None, None), DType::F32) {
        Err(ModelError::MissingTensor(n)) => assert_eq!(n, victim),
        other => panic!("expected a missing-tensor error, got {:?}", other.err()),
    }
    match load_scene_flow_bytes(&rewrite(None, Some(victim), None), DType::F32) {
        Err(e @ ModelError::WrongShape { .. }) => assert!(e.to_string().contains(victim), "{e}"),
        other => panic!("expected a wrong-shape error, got {:?}", other.err()),
    }
    match RcpFlowEstimator::from_bytes(&rewrite(None, None, Some("extra.weight"))) {
        Err(ModelError::UnexpectedTensor(n)) => assert_eq!(n, "extra.weight"),
        Err(e) => panic!("expected an unexpected-tensor error, got {e}"),
        Ok(_) => panic!("expected an unexpected-tensor error"),
    }
    // a file without the format version
    let plain = safetensors::serialize(st.tensors(), None).unwrap();
    let e = load_scene_flow_bytes(&plain, DType::F32)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("format"), "{e}");
    assert!(matches!(
        RcpFlowEstimator::from_bytes(b"garbage"),
        Err(ModelError::Safetensors(_))
    ));
    Ok(())
}

#[test]
fn training_init_starts_each_iteration_at_the_identity_and_gates_the_matching() -> Result<()> {
    let cfg = RcpConfig {
        gated_matching: true,
        ..RcpConfig::default()
    };
    let vm = VarMap::new();
    let net = SceneFlowNet::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), &cfg)?;
    crate::weights::training_init(&vm, 5)?;
    let src = scene(256, 1);
    let tgt = moved(&scene(256, 2), [0.3, 0.0, 0.2]);
    let (src_t, tgt_t) = (
        points_tensor(&src, DType::F32)?,
        points_tensor(&tgt, DType::F32)?,
    );
    let (preds, matched) = net.forward_with_matching(&src_t, &tgt_t, 2, Mode::Train)?;
    // zeroed flow heads: prediction 0 is exactly zero (gate 0, zero residual) and so is every
    // iteration's change, while the matching alone still proposes a flow of its own
    assert_eq!(max_abs_diff(&preds[0], &preds[0].zeros_like()?), 0.0);
    assert_eq!(max_abs_diff(&preds[2], &preds[0]), 0.0);
    assert!(max_abs_diff(&matched, &matched.zeros_like()?) > 1e-3);
    // the gate and the matching features are reached by a loss on the matched flow and the
    // predictions (an iteration starts from detached positions, so prediction 0 carries the gate)
    let loss = ((&matched - 0.1)?.abs()?.mean_all()?
        + (&preds[0] - 0.1)?.sqr()?.mean_all()?
        + (&preds[2] - 0.1)?.sqr()?.mean_all()?)?;
    let grads = loss.backward()?;
    let data = vm.data().lock().unwrap();
    for name in [
        "feature_matching.gate",
        "feature_matching.epsilon",
        "feature_matching.extract_glob.sa3.mlp_convs.0.weight",
        "flow_regressor.fc.2.weight",
    ] {
        let g = grads.get(data[name].as_tensor());
        assert!(g.is_some(), "{name} gets no gradient");
    }
    drop(data);
    // the gate is part of the weight file and the configuration round-trips
    let dir = std::env::temp_dir().join(format!("rcp-gated-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("w.safetensors");
    save_weights(&vm, &cfg, &path, &HashMap::new()).unwrap();
    let (_, vm2, cfg2) = load_scene_flow(&path, DType::F32).unwrap();
    assert_eq!(cfg2, cfg);
    assert!(
        vm2.data()
            .lock()
            .unwrap()
            .contains_key("feature_matching.gate")
    );
    std::fs::remove_dir_all(&dir).unwrap();
    Ok(())
}
