use vla_attc::model::*;
fn obs(k: usize) -> RawObservation {
    let img = |seed: u8| Pixels::Rgb8 { height: 224, width: 224, data: (0..224 * 224 * 3).map(|i| ((i * 7) as u8).wrapping_add(seed).wrapping_add(k as u8)).collect() };
    RawObservation { images: vec![RawImage { camera: "base_0_rgb".into(), pixels: img(0) }, RawImage { camera: "left_wrist_0_rgb".into(), pixels: img(99) }], state: vec![0.1 + 0.01 * k as f32; 8], instruction: String::new(), token_ids: (0..(48 - 5 * (k as u32 % 3))).map(|i| 4 + i % 200).collect() }
}
fn d(a: &[f32], b: &[f32]) -> f32 { a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max) }
fn flat(t: &candle_core::Tensor) -> Vec<f32> { t.flatten_all().unwrap().to_vec1::<f32>().unwrap() }
#[test]
fn bench_equiv() {
    let p = Policy::load(std::path::Path::new("/tmp/benchckpt"), &LoadOptions::default()).unwrap();
    let o: Vec<PreparedObservation> = (0..4).map(|k| p.preprocess(&obs(k)).unwrap()).collect();
    let refs: Vec<&PreparedObservation> = o.iter().collect();
    let b = p.prefill_batch(&refs, true).unwrap();
    let mut worst = 0f32; let mut ident = true;
    let alone: Vec<PrefixContext> = o.iter().map(|x| p.prefill_with(x, true).unwrap()).collect();
    for (x, y) in b.iter().zip(&alone) {
        for ((ka, va), (kb, vb)) in x.cache().layers.iter().zip(&y.cache().layers) {
            let e = d(&flat(ka), &flat(kb)).max(d(&flat(va), &flat(vb)));
            ident &= e == 0.0; worst = worst.max(e);
        }
        for (ha, hb) in x.hidden().iter().zip(y.hidden()) { let e = d(&flat(ha), &flat(hb)); ident &= e == 0.0; worst = worst.max(e); }
    }
    eprintln!("prefill_batch(4) vs alone: K/V+hidden max {worst:.3e} identical {ident}");
    let per = 50 * 32;
    let noise: Vec<f32> = (0..8 * per).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
    // groups: ctx0 2 rows k=0, ctx1 1 row at k=3, ctx2 4 rows, ctx3 1 row
    let rows = [2usize, 1, 4, 1];
    let mut off = 0;
    let mut groups = Vec::new();
    for (i, &n) in rows.iter().enumerate() { groups.push(p.step_group(&alone[i], &noise[off * per..(off + n) * per], n, 10, None).unwrap()); off += n; }
    groups[1].k = 3;
    let starts: Vec<(Vec<f32>, usize)> = groups.iter().map(|g| (g.actions().unwrap(), g.k)).collect();
    p.euler_step(&mut groups).unwrap();
    for (i, g) in groups.iter().enumerate() {
        let mut one = [p.step_group(&alone[i], &starts[i].0, rows[i], 10, None).unwrap()];
        one[0].k = starts[i].1;
        p.euler_step(&mut one).unwrap();
        let e = d(&g.actions().unwrap(), &one[0].actions().unwrap());
        eprintln!("step group {i} ({} rows, k={}): vs alone {e:.3e}", rows[i], starts[i].1);
    }
    // full sample: same ctx, different context groups
    let full: Vec<f32> = p.sample(&b[2], &noise[..per], 1, 10).unwrap();
    let full_alone: Vec<f32> = p.sample(&alone[2], &noise[..per], 1, 10).unwrap();
    eprintln!("sample from batched ctx vs alone ctx: {:.3e}", d(&full, &full_alone));
}
