//! Invariances the server relies on: N samples in one call equal N single calls with the
//! same noise; one shared prefill equals separate prefills.

mod common;

use common::{fixture_dir, max_abs_diff, Golden};
use vla_attc::model::{LoadOptions, Policy};

#[test]
fn batched_samples_equal_single_calls() {
    for kind in ["tiny_pi0", "tiny_pi05"] {
        let p = Policy::load(&fixture_dir(kind), &LoadOptions::default()).unwrap();
        let g = Golden::load(kind);
        let obs = p.preprocess(&g.observation(1)).unwrap();
        let ctx = p.prefill(&obs).unwrap();
        let noise = g
            .get("ttc.noise")
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let per = 50 * 32;
        let batched = p.sample(&ctx, &noise, 4, 5).unwrap();
        for i in 0..4 {
            // A fresh prefill each time: shared prefill == separate prefills too.
            let ctx_i = p.prefill(&obs).unwrap();
            let single = p
                .sample(&ctx_i, &noise[i * per..(i + 1) * per], 1, 5)
                .unwrap();
            let e = max_abs_diff(&single, &batched[i * per..(i + 1) * per]);
            assert!(e < 1e-5, "{kind} sample {i}: batched differs by {e}");
        }
    }
}
