//! The model layer of the iteration-level scheduler: several observations in one
//! `prefill_batch`, sampling rows of several requests (own contexts, own times, joining
//! mid-flight) in one `euler_step`, critic pairs of several contexts in one
//! `compare_groups`. Each equals its request run alone within 1e-5, and the LeRobot goldens
//! still hold within 1e-4 through the batched paths.

mod common;

use candle_core::{Device, Tensor};
use common::{fixture_dir, max_abs_diff, Golden};
use vla_attc::model::critic::{Critic, CriticGroup};
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::{
    LoadOptions, Placement, Policy, PolicyKind, Precision, PrefixContext, PreparedObservation,
    StepGroup,
};

const ALONE: f32 = 1e-5;
const LEROBOT: f32 = 1e-4;

fn flat(t: &Tensor) -> Vec<f32> {
    t.to_dtype(candle_core::DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

/// The two golden rows, and a third observation with another prompt length and, when the
/// checkpoint has two cameras, only one camera (so the three prefixes all differ in length).
fn observations(p: &Policy, g: &Golden) -> Vec<PreparedObservation> {
    let o0 = p.preprocess(&g.observation(0)).unwrap();
    let o1 = p.preprocess(&g.observation(1)).unwrap();
    let mut raw = g.observation(1);
    raw.images.truncate(1);
    raw.token_ids = (0..5).map(|i| 3 + 2 * i).collect();
    let o2 = p.preprocess(&raw).unwrap();
    vec![o0, o1, o2]
}

fn assert_same_context(a: &PrefixContext, b: &PrefixContext, what: &str) {
    assert_eq!(
        a.prefix_tokens(),
        b.prefix_tokens(),
        "{what}: prefix length"
    );
    let mut worst = 0f32;
    for ((ka, va), (kb, vb)) in a.cache().layers.iter().zip(&b.cache().layers) {
        assert_eq!(ka.dims(), kb.dims(), "{what}: K shape");
        worst = worst
            .max(max_abs_diff(&flat(ka), &flat(kb)))
            .max(max_abs_diff(&flat(va), &flat(vb)));
    }
    assert_eq!(a.hidden().len(), b.hidden().len(), "{what}: hidden layers");
    // Hidden states grow with depth (SmolVLA's prefix is scaled by sqrt(width), values ~30):
    // their budget is relative to their magnitude.
    for (ha, hb) in a.hidden().iter().zip(b.hidden()) {
        let (fa, fb) = (flat(ha), flat(hb));
        let scale = fb.iter().fold(1f32, |m, v| m.max(v.abs()));
        worst = worst.max(max_abs_diff(&fa, &fb) / scale);
    }
    assert_eq!(flat(a.state()), flat(b.state()), "{what}: state");
    assert!(
        worst < ALONE,
        "{what}: K/V or (relative) hidden off by {worst}"
    );
    eprintln!("{what}: K/V and hidden max abs diff vs alone {worst:.2e}");
}

fn prefill_batch_equals_alone(kind: &str) {
    let p = Policy::load(&fixture_dir(kind), &LoadOptions::default()).unwrap();
    let g = Golden::load(kind);
    let obs = observations(&p, &g);
    let lens: Vec<usize> = obs.iter().map(|o| o.tokens.len()).collect();
    assert!(lens[0] != lens[2] && lens[1] != lens[2], "{lens:?}");
    // Batch order 2, 0, 1: the golden rows are not first.
    let order = [2usize, 0, 1];
    for keep_hidden in [false, true] {
        let refs: Vec<&PreparedObservation> = order.iter().map(|&i| &obs[i]).collect();
        let batched = p.prefill_batch(&refs, keep_hidden).unwrap();
        assert_eq!(batched.len(), 3);
        for (&i, ctx) in order.iter().zip(&batched) {
            let alone = p.prefill_with(&obs[i], keep_hidden).unwrap();
            assert_same_context(ctx, &alone, &format!("{kind} obs {i} hidden {keep_hidden}"));
            assert!(ctx.byte_size() == alone.byte_size());
            // The sampled actions, and for the golden rows LeRobot's.
            let noise = g.row_f32("in.noise", i.min(1));
            let steps = p.info().default_steps;
            let from_batch = p.sample(ctx, &noise, 1, steps).unwrap();
            let from_alone = p.sample(&alone, &noise, 1, steps).unwrap();
            let e = max_abs_diff(&from_batch, &from_alone);
            assert!(e < ALONE, "{kind} obs {i}: actions off by {e} vs alone");
            if i < 2 {
                let e = max_abs_diff(&from_batch, &g.row_f32("out.actions_padded_norm", i));
                assert!(e < LEROBOT, "{kind} row {i}: actions off by {e} vs LeRobot");
                eprintln!("{kind} row {i} via prefill_batch: {e:.2e} vs LeRobot");
            }
        }
    }
    assert!(p.prefill_batch(&[], false).unwrap().is_empty());
}

#[test]
fn pi0_prefill_batch_equals_prefill_alone() {
    prefill_batch_equals_alone("tiny_pi0");
}

#[test]
fn pi05_prefill_batch_equals_prefill_alone() {
    prefill_batch_equals_alone("tiny_pi05");
}

#[test]
fn smolvla_prefill_batch_equals_prefill_alone() {
    prefill_batch_equals_alone("tiny_smolvla");
}

/// A request of the scheduler: its context, noise, row count, step count, and the
/// iteration at which it joins.
struct Request {
    ctx: usize,
    noise: Vec<f32>,
    n: usize,
    steps: usize,
    joins_at: usize,
}

/// Runs `requests` the way an iteration-level scheduler does: each iteration one
/// `euler_step` over every active group; a request joins at its iteration and leaves when
/// done. Returns each request's final padded actions.
fn schedule(p: &Policy, ctxs: &[PrefixContext], requests: &[Request]) -> Vec<Vec<f32>> {
    let mut done: Vec<Option<Vec<f32>>> = vec![None; requests.len()];
    let mut active: Vec<(usize, StepGroup<'_>)> = Vec::new();
    let mut iteration = 0;
    let mut mixed_steps = false;
    while done.iter().any(Option::is_none) {
        for (i, r) in requests.iter().enumerate() {
            if r.joins_at == iteration {
                let g = p
                    .step_group(&ctxs[r.ctx], &r.noise, r.n, r.steps, None)
                    .unwrap();
                active.push((i, g));
            }
        }
        let (ids, mut groups): (Vec<usize>, Vec<StepGroup<'_>>) = active.drain(..).unzip();
        if groups.len() > 1 {
            let k0 = groups[0].k;
            mixed_steps |= groups.iter().any(|g| g.k != k0);
        }
        p.euler_step(&mut groups).unwrap();
        for (i, g) in ids.into_iter().zip(groups) {
            if g.is_done() {
                done[i] = Some(g.into_actions().unwrap());
            } else {
                active.push((i, g));
            }
        }
        iteration += 1;
    }
    assert!(
        mixed_steps,
        "the schedule never stepped groups at different k"
    );
    done.into_iter().map(Option::unwrap).collect()
}

fn euler_step_groups_equal_alone(p: &Policy, ctxs: &[PrefixContext], requests: &[Request]) {
    let together = schedule(p, ctxs, requests);
    for (i, (r, got)) in requests.iter().zip(&together).enumerate() {
        let alone = p.sample(&ctxs[r.ctx], &r.noise, r.n, r.steps).unwrap();
        let e = max_abs_diff(got, &alone);
        assert!(e < ALONE, "request {i}: stepped with others, off by {e}");
        eprintln!(
            "request {i} ({} rows, {} steps, joins at {}): {e:.2e} vs alone",
            r.n, r.steps, r.joins_at
        );
    }
}

fn golden_requests(p: &Policy, g: &Golden) -> Vec<Request> {
    let steps = p.info().default_steps;
    let ttc = flat(g.get("ttc.noise"));
    vec![
        // Golden row 0 from the start.
        Request {
            ctx: 0,
            noise: g.row_f32("in.noise", 0),
            n: 1,
            steps,
            joins_at: 0,
        },
        // The shared-prefix case (4 rows on row 0's context), 5 steps, joining at iteration 2.
        Request {
            ctx: 0,
            noise: ttc.clone(),
            n: 4,
            steps: 5,
            joins_at: 2,
        },
        // Golden row 1 joining mid-flight, at iteration 3.
        Request {
            ctx: 1,
            noise: g.row_f32("in.noise", 1),
            n: 1,
            steps,
            joins_at: 3,
        },
        // The third observation (another prefix length), 2 rows, joining at iteration 1.
        Request {
            ctx: 2,
            noise: ttc[..2 * 50 * 32].to_vec(),
            n: 2,
            steps: 7,
            joins_at: 1,
        },
    ]
}

fn euler_step_golden(kind: &str) {
    let p = Policy::load(&fixture_dir(kind), &LoadOptions::default()).unwrap();
    let g = Golden::load(kind);
    let obs = observations(&p, &g);
    let refs: Vec<&PreparedObservation> = obs.iter().collect();
    let ctxs = p.prefill_batch(&refs, false).unwrap();
    let requests = golden_requests(&p, &g);
    euler_step_groups_equal_alone(&p, &ctxs, &requests);
    // And against LeRobot, through the batched prefill and the grouped steps.
    let out = schedule(&p, &ctxs, &requests);
    for (i, row) in [(0usize, 0usize), (2, 1)] {
        let e = max_abs_diff(&out[i], &g.row_f32("out.actions_padded_norm", row));
        assert!(e < LEROBOT, "{kind} row {row}: off by {e} vs LeRobot");
        eprintln!("{kind} row {row} stepped with others: {e:.2e} vs LeRobot");
    }
}

#[test]
fn pi0_euler_step_groups_equal_alone_and_lerobot() {
    euler_step_golden("tiny_pi0");
}

#[test]
fn pi05_euler_step_groups_equal_alone_and_lerobot() {
    euler_step_golden("tiny_pi05");
}

#[test]
fn smolvla_euler_step_groups_equal_alone_and_lerobot() {
    euler_step_golden("tiny_smolvla");
}

#[test]
fn make_tiny_groups_equal_alone_f32() {
    make_tiny_groups_equal_alone(Precision::F32);
}

/// bf16 on the CPU stands in for CUDA's path here (`serve` refuses bf16 on CPU). The
/// OpenBLAS run in CI skips it: that build's f32 parts (SigLIP, the projections) round a
/// row by its position in the batch, 1 f32 ulp, which bf16 turns into a few bf16 ulps.
#[test]
fn make_tiny_groups_equal_alone_bf16() {
    make_tiny_groups_equal_alone(Precision::Bf16);
}

/// A make-tiny checkpoint in f32 or bf16 (bf16 takes the composed attention, one group at a
/// time: the path CUDA and bf16 serve with).
fn make_tiny_groups_equal_alone(precision: Precision) {
    for kind in [PolicyKind::Pi0, PolicyKind::Pi05] {
        let dir = tempfile::tempdir().unwrap();
        write_checkpoint(&MakeTinyOptions {
            kind,
            preset: Preset::Tiny,
            seed: 3,
            out: dir.path().to_path_buf(),
        })
        .unwrap();
        let opts = LoadOptions {
            placement: Placement {
                device: Device::Cpu,
                precision,
            },
            ..Default::default()
        };
        let p = Policy::load(dir.path(), &opts).unwrap();
        let info = p.info().clone();
        let obs: Vec<PreparedObservation> = (0..3)
            .map(|k| {
                let mut raw = vla_attc::model::RawObservation {
                    state: (0..info.state_dim).map(|i| 0.1 * (i + k) as f32).collect(),
                    token_ids: (0..(4 + 3 * k as u32)).map(|i| 2 + i * 5).collect(),
                    ..Default::default()
                };
                for (c, cam) in info.cameras.iter().enumerate().take(1 + k % 2) {
                    raw.images.push(vla_attc::model::RawImage {
                        camera: cam.clone(),
                        pixels: vla_attc::model::Pixels::Rgb8 {
                            height: 16,
                            width: 16,
                            data: (0..16 * 16 * 3)
                                .map(|i| ((i * 7 + c * 31 + k * 11) % 256) as u8)
                                .collect(),
                        },
                    });
                }
                p.preprocess(&raw).unwrap()
            })
            .collect();
        let refs: Vec<&PreparedObservation> = obs.iter().collect();
        let ctxs = p.prefill_batch(&refs, true).unwrap();
        let tol = if precision == Precision::Bf16 {
            2e-2
        } else {
            ALONE
        };
        let mut worst = 0f32;
        for (o, ctx) in obs.iter().zip(&ctxs) {
            let alone = p.prefill_with(o, true).unwrap();
            for ((ka, va), (kb, vb)) in ctx.cache().layers.iter().zip(&alone.cache().layers) {
                worst = worst
                    .max(max_abs_diff(&flat(ka), &flat(kb)))
                    .max(max_abs_diff(&flat(va), &flat(vb)));
            }
        }
        assert!(
            worst < tol,
            "{kind:?} {precision:?}: batched prefill K/V off by {worst}"
        );
        let per = info.horizon * info.max_action_dim;
        let noise = |n: usize, s: usize| -> Vec<f32> {
            (0..n * per)
                .map(|i| (((i * 31 + s * 7) % 97) as f32 / 48.0) - 1.0)
                .collect()
        };
        let requests = vec![
            Request {
                ctx: 0,
                noise: noise(2, 0),
                n: 2,
                steps: 6,
                joins_at: 0,
            },
            Request {
                ctx: 1,
                noise: noise(1, 1),
                n: 1,
                steps: 4,
                joins_at: 1,
            },
            Request {
                ctx: 2,
                noise: noise(3, 2),
                n: 3,
                steps: 6,
                joins_at: 2,
            },
        ];
        let together = schedule(&p, &ctxs, &requests);
        for (i, (r, got)) in requests.iter().zip(&together).enumerate() {
            let alone = p.sample(&ctxs[r.ctx], &r.noise, r.n, r.steps).unwrap();
            let e = max_abs_diff(got, &alone);
            assert!(e < tol, "{kind:?} {precision:?} request {i}: off by {e}");
            eprintln!("{kind:?} {precision:?} request {i}: {e:.2e} vs alone");
        }
    }
}

#[test]
fn euler_step_refuses_a_finished_group_and_steps_nothing_for_none() {
    let p = Policy::load(&fixture_dir("tiny_pi0"), &LoadOptions::default()).unwrap();
    let g = Golden::load("tiny_pi0");
    let ctx = p
        .prefill(&p.preprocess(&g.observation(0)).unwrap())
        .unwrap();
    let mut groups = [p
        .step_group(&ctx, &g.row_f32("in.noise", 0), 1, 1, None)
        .unwrap()];
    assert_eq!(groups[0].t(), 1.0);
    p.euler_step(&mut groups).unwrap();
    assert!(groups[0].is_done());
    assert!(p.euler_step(&mut groups).is_err());
    p.euler_step(&mut []).unwrap();
    assert!(p.step_group(&ctx, &[0.0; 3], 1, 10, None).is_err());
    assert!(p
        .step_group(&ctx, &g.row_f32("in.noise", 0), 1, 0, None)
        .is_err());
}

#[test]
fn critic_groups_equal_separate_compares() {
    let policy = Policy::load(&fixture_dir("tiny_pi0"), &LoadOptions::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    Critic::write_random(&policy, 32, 7, dir.path()).unwrap();
    let critic = Critic::load(dir.path(), &policy).unwrap();
    let g = Golden::load("tiny_pi0");
    let obs = observations(&policy, &g);
    let refs: Vec<&PreparedObservation> = obs.iter().collect();
    let ctxs = policy.prefill_batch(&refs, true).unwrap();
    let cctxs: Vec<_> = ctxs
        .iter()
        .map(|c| critic.context(&policy, c).unwrap())
        .collect();
    let len = 50 * 7;
    // Candidates per context, and a different number of pairs per group.
    let pairs = [3usize, 1, 2];
    let chunks: Vec<Vec<f32>> = ctxs
        .iter()
        .zip(pairs)
        .enumerate()
        .map(|(k, (ctx, n))| {
            let noise: Vec<f32> = (0..2 * n * 50 * 32)
                .map(|i| (((i * 37 + k * 5) % 101) as f32 / 50.0) - 1.0)
                .collect();
            policy.slice_actions(&policy.sample(ctx, &noise, 2 * n, 3).unwrap(), 2 * n)
        })
        .collect();
    let groups: Vec<CriticGroup<'_>> = chunks
        .iter()
        .zip(&cctxs)
        .zip(pairs)
        .map(|((c, cctx), n)| CriticGroup {
            ctx: cctx,
            a: &c[..n * len],
            b: &c[n * len..2 * n * len],
            n,
        })
        .collect();
    for symmetric in [false, true] {
        let together = critic.compare_groups(&groups, symmetric).unwrap();
        assert_eq!(together.len(), 3);
        for (k, (grp, got)) in groups.iter().zip(&together).enumerate() {
            let alone = critic
                .compare(grp.ctx, grp.a, grp.b, grp.n, symmetric)
                .unwrap();
            assert_eq!(got.len(), grp.n);
            let e = max_abs_diff(got, &alone);
            assert!(e < ALONE, "group {k} symmetric {symmetric}: off by {e}");
            eprintln!("critic group {k} symmetric {symmetric}: {e:.2e} vs compare");
            if symmetric {
                let swapped = CriticGroup {
                    a: grp.b,
                    b: grp.a,
                    ..*grp
                };
                let back = critic.compare_groups(&[swapped], true).unwrap();
                for (x, y) in got.iter().zip(&back[0]) {
                    assert_eq!(x + y, 1.0, "symmetric mode: p(a,b) + p(b,a) must be 1");
                }
            }
        }
    }
    assert!(critic.compare_groups(&[], true).unwrap().is_empty());
}
