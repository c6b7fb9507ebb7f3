//! What the model trains on after normalisation: per-dimension statistics of the normalised
//! actions of a dataset, over every valid step of every training sample.
use fram::data::Dataset;

/// Per action dimension: (std of the normalised values, min, max of the raw values).
pub fn normalized_action_stats(ds: &Dataset) -> Vec<(f64, f64, f64)> {
    let samples = ds.train_samples();
    let mut cols: Vec<Vec<f64>> = Vec::new();
    let mut raw: Vec<(f64, f64)> = Vec::new();
    for chunk in samples.chunks(64) {
        let r = ds.batch(chunk, 8, None, 0).expect("batch");
        let mut n = r.clone();
        ds.normalize_batch(&mut n);
        let da = n.action_dim;
        if cols.is_empty() {
            cols = vec![Vec::new(); da];
            raw = vec![(f64::INFINITY, f64::NEG_INFINITY); da];
        }
        // Only the chunk's first step: every frame's own action once.
        for b in 0..n.batch {
            if n.action_mask[b * n.horizon] == 0.0 {
                continue;
            }
            let o = b * n.horizon * da;
            for c in 0..da {
                cols[c].push(f64::from(n.actions[o + c]));
                let x = f64::from(r.actions[o + c]);
                raw[c] = (raw[c].0.min(x), raw[c].1.max(x));
            }
        }
    }
    cols.iter()
        .zip(raw)
        .map(|(v, (lo, hi))| {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64;
            (var.sqrt(), lo, hi)
        })
        .collect()
}
