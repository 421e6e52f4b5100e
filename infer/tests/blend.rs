//! The guide's blended re-query loop against a NumPy transcription of its `ACTInferenceLoop`
//! (tests/interop/make_blend_fixture.py, fixture tests/fixtures/blend_loop.json).

use std::path::Path;

use act_infer::Execution;
use act_infer::execution::Executor;

#[test]
fn blend_matches_the_guides_loop() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/blend_loop.json");
    let f: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
    let cases = f["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 3);
    for c in cases {
        let chunk_size = c["chunk_size"].as_u64().unwrap() as usize;
        let query_freq = c["query_freq"].as_u64().unwrap() as usize;
        let temperature = c["temporal_temp"].as_f64().unwrap();
        let chunks: Vec<Vec<Vec<f32>>> = serde_json::from_value(c["chunks"].clone()).unwrap();
        let actions: Vec<Vec<f64>> = serde_json::from_value(c["actions"].clone()).unwrap();
        let mut ex = Executor::new(
            Execution::Blend {
                query_freq,
                temperature,
            },
            chunk_size,
        );
        let mut given = chunks.into_iter();
        let mut queried = 0;
        for (t, want) in actions.iter().enumerate() {
            let chunk = ex.needs_chunk().then(|| {
                queried += 1;
                given.next().unwrap()
            });
            let got = ex.step(chunk).unwrap();
            for (g, w) in got.iter().zip(want) {
                assert!(
                    (*g as f64 - w).abs() <= 1e-5 * w.abs().max(1.0),
                    "query_freq {query_freq} step {t}: {g} against {w}"
                );
            }
        }
        assert_eq!(queried, actions.len().div_ceil(query_freq));
        assert!(given.next().is_none());
        // A reset starts the loop over: the next step queries.
        ex.reset();
        assert!(ex.needs_chunk());
    }
}
