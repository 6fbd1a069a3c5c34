//! Any bytes given to the bundle loader give a bundle or an error, never a panic, a hang
//! or an unbounded allocation. Seeds: `tests/corpus/bundle/` and a bundle written by
//! `cargo test --test bundle_file write_corpus -- --ignored`.
#![no_main]

use facecompose::engine::model::Bundle;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(bundle) = Bundle::from_bytes(data) {
        // What loads must write back to bytes that load to the same bundle.
        let again = Bundle::from_bytes(&bundle.to_bytes()).expect("a loaded bundle re-loads");
        assert_eq!(again, bundle);
    }
});
