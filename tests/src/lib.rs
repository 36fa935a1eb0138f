//! Support for the cross-crate tests: one test body, two targets.
//!
//! `portable_test!` declares a test that runs under `cargo test` natively and under
//! `wasm-bindgen-test` in headless Chromium when built for `wasm32-unknown-unknown`.

/// Declare a test that runs natively and in the browser from the same body.
#[macro_export]
macro_rules! portable_test {
    ($(#[$m:meta])* fn $name:ident() $body:block) => {
        $(#[$m])*
        #[cfg_attr(target_family = "wasm", wasm_bindgen_test::wasm_bindgen_test)]
        #[cfg_attr(not(target_family = "wasm"), test)]
        fn $name() $body
    };
}

/// The mutation fuzzer of the file readers (native only: it times inputs and catches panics).
#[cfg(not(target_family = "wasm"))]
pub mod fuzz;
