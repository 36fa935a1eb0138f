//! The BC policy: its max over points, its gradient and that it fits a demonstration.

use alloc::vec::Vec;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;

use super::*;
use crate::perception::checkpoint::{self, Adam};
use crate::perception::data::{synthetic_trajectory, SyntheticConfig};

fn tiny(act_dim: usize) -> BcConfig {
    BcConfig {
        act_dim,
        object_points: 48,
        hand_points: 16,
        goal_points: 48,
        point_mlp: alloc::vec![32, 64],
        head: alloc::vec![64],
    }
}

#[test]
fn max_over_points_gives_each_channel_one_arg_max_even_at_ties() {
    // Channel 0 of batch 0 is tied between points 0 and 2: the value is the max, and the gradient
    // (of the sum) is 1 at one point per (batch, channel), 0 elsewhere.
    let v: Vec<f32> = alloc::vec![3.0, -1.0, 0.5, 2.0, 3.0, 4.0, -2.0, 7.0, 1.0, 1.0, 0.0, -5.0];
    let x = Var::from_tensor(&Tensor::from_vec(v, (2, 3, 2), &Device::Cpu).unwrap()).unwrap();
    let y = max_over_points(x.as_tensor()).unwrap();
    assert_eq!(y.to_vec2::<f32>().unwrap(), [[3.0, 4.0], [1.0, 7.0]]);
    let want = candle_core::Tensor::max(x.as_tensor(), 1).unwrap();
    assert_eq!(y.to_vec2::<f32>().unwrap(), want.to_vec2::<f32>().unwrap());
    let g = y.sum_all().unwrap().backward().unwrap();
    let g: Vec<Vec<Vec<f32>>> = g.get(x.as_tensor()).unwrap().to_vec3().unwrap();
    for (b, gb) in g.iter().enumerate() {
        for c in 0..2 {
            let col: Vec<f32> = gb.iter().map(|p| p[c]).collect();
            assert_eq!(col.iter().sum::<f32>(), 1.0, "batch {b} channel {c}: {col:?}");
            assert_eq!(col.iter().filter(|&&w| w == 1.0).count(), 1, "batch {b} channel {c}: {col:?}");
        }
    }
}

#[test]
fn policy_weight_gradient_matches_central_differences_with_repeated_points() {
    // A subsample that repeats a point makes exact ties in the max over points; the gradient of the
    // first point layer's weights must still be the derivative of the function (candle's `max`
    // backward would count each copy).
    let vm = VarMap::new();
    let cfg = BcConfig { point_mlp: alloc::vec![5, 4], head: alloc::vec![6], ..tiny(3) };
    let pol = BcPolicy::new(cfg, checkpoint::seeded_var_builder(&vm, 1, DType::F64, &Device::Cpu)).unwrap();
    let mut rng = Pcg32::new(4, 0);
    let mut pts: Vec<[f32; 3]> =
        (0..6).map(|_| [rng.uniform_f32(), rng.uniform_f32(), rng.uniform_f32()]).collect();
    pts.extend_from_within(..6); // every point twice
    let labels = (0..12).map(|i| [PointLabel::Object, PointLabel::Hand, PointLabel::Goal][i % 3]).collect();
    let inp = BcInput { points: pts, labels };
    let x = input_tensor(&[&inp], &Device::Cpu).unwrap().to_dtype(DType::F64).unwrap();
    let w: Vec<f64> = (0..3).map(|_| f64::from(rng.normal_f32())).collect();
    let w = Tensor::from_vec(w, (1, 3), &Device::Cpu).unwrap();
    let var = vm.data().lock().unwrap().get("point.l0.weight").unwrap().clone();
    let w0 = var.as_tensor().copy().unwrap();
    let f = |k: &Tensor| -> candle_core::Result<f64> {
        var.set(k)?;
        (pol.forward(&x)? * &w)?.sum_all()?.to_scalar()
    };
    var.set(&w0).unwrap();
    let g = (pol.forward(&x).unwrap() * &w).unwrap().sum_all().unwrap().backward().unwrap();
    let g: Vec<f64> = g.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let base: Vec<f64> = w0.flatten_all().unwrap().to_vec1().unwrap();
    let mut worst = 0f64;
    let mut largest = 0f64;
    for i in 0..base.len() {
        let at = |d: f64| {
            let mut p = base.clone();
            p[i] += d;
            f(&Tensor::from_vec(p, w0.shape(), &Device::Cpu).unwrap()).unwrap()
        };
        let fd = (at(1e-6) - at(-1e-6)) / 2e-6;
        largest = largest.max(fd.abs());
        worst = worst.max((g[i] - fd).abs() / fd.abs().max(1e-3));
    }
    std::println!("worst relative gradient error {worst}, largest derivative {largest}");
    assert!(largest > 1e-3, "the check is vacuous: all derivatives below {largest}");
    assert!(worst < 1e-5, "weight gradient error {worst}");
}

#[test]
fn bc_overfits_a_single_demonstration() {
    // One synthetic demonstration (a ball hand pushing dough, 50 steps, 3-D actions in 5 constant
    // segments): the 50 (input, action) pairs built as `train bc` builds them, fitted with Adam.
    // The loss must fall 100-fold and every predicted action component lie within 0.1 of its target
    // (predicting the mean action would leave errors above 0.5).
    let sc = SyntheticConfig { particles: 300, hand_points: 60, frames: 51, ..Default::default() };
    let t = synthetic_trajectory(&sc, &mut Pcg32::new(11, 0));
    let cfg = tiny(3);
    let hold = t.frame_of_step();
    let mut rng = Pcg32::new(2, 0);
    let inputs: Vec<BcInput> = (0..t.actions.len())
        .map(|s| BcInput::from_trajectory(&t, &hold, s, &cfg, &mut rng).unwrap())
        .collect();
    let refs: Vec<&BcInput> = inputs.iter().collect();
    let dev = Device::Cpu;
    let x = input_tensor(&refs, &dev).unwrap();
    let target: Vec<f32> = t.actions.iter().flatten().copied().collect();
    let target = Tensor::from_vec(target, (t.actions.len(), 3), &dev).unwrap();
    let mean = target.mean_keepdim(0).unwrap();
    let spread: f32 =
        target.broadcast_sub(&mean).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    let vm = VarMap::new();
    let pol = BcPolicy::new(cfg, checkpoint::seeded_var_builder(&vm, 0, DType::F32, &dev)).unwrap();
    let mut opt = Adam::new(&vm, 3e-3).unwrap();
    let first: f32 = pol.loss(&x, &target).unwrap().to_scalar().unwrap();
    for _ in 0..2000 {
        let l = pol.loss(&x, &target).unwrap();
        opt.step(&l.backward().unwrap()).unwrap();
    }
    let last: f32 = pol.loss(&x, &target).unwrap().to_scalar().unwrap();
    let err: f32 =
        (pol.forward(&x).unwrap() - &target).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    std::println!("loss {first} → {last}, largest action error {err}, mean-action error {spread}");
    assert!(spread > 0.5, "the demonstration's actions barely vary ({spread})");
    assert!(last < first / 100.0, "loss {first} → {last}");
    assert!(err < 0.1, "largest action error {err}");
    // The single-input path gives the batch's prediction.
    let one = pol.act(&inputs[7], &dev).unwrap();
    let batch: Vec<f32> = pol.forward(&x).unwrap().get(7).unwrap().to_vec1().unwrap();
    for (a, b) in one.iter().zip(&batch) {
        assert!((a - b).abs() < 1e-5, "{one:?} vs {batch:?}");
    }
}

#[test]
fn inputs_are_seeded_subsamples_without_repeats() {
    let mut rng = Pcg32::new(3, 0);
    let cloud: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 0.0]).collect();
    let cfg = BcConfig { object_points: 100, hand_points: 5, goal_points: 7, ..tiny(3) };
    let a = BcInput::new(&cloud, &cloud[..3], &cloud, &cfg, &mut rng).unwrap();
    assert_eq!(a.points.len(), 112);
    let mut objs: Vec<u32> = a.points[..100].iter().map(|p| p[0] as u32).collect();
    objs.sort_unstable();
    assert_eq!(objs, (0..100).collect::<Vec<_>>(), "every object point once");
    // A 3-point hand cloud asked for 5: all three, then repeats.
    let mut hands: Vec<u32> = a.points[100..103].iter().map(|p| p[0] as u32).collect();
    hands.sort_unstable();
    assert_eq!(hands, [0, 1, 2]);
    assert_eq!(a.labels[99..101], [PointLabel::Object, PointLabel::Hand]);
    assert_eq!(a.labels[111], PointLabel::Goal);
    let b = BcInput::new(&cloud, &cloud[..3], &cloud, &cfg, &mut Pcg32::new(3, 0)).unwrap();
    assert_eq!(a, b);
    let e = BcInput::new(&cloud, &[], &cloud, &cfg, &mut rng).unwrap_err();
    assert!(e.to_string().contains("hand cloud is empty"), "{e}");
}
