//! `dexdeform-web`: thin wasm-bindgen types over `dexdeform-core`. Errors cross the boundary as
//! JavaScript `Error`s carrying the same message as natively.

use wasm_bindgen::prelude::*;

/// The version of the core this module was built from.
#[wasm_bindgen]
pub fn version() -> String {
    dexdeform_core::VERSION.to_string()
}

/// A core error as a JavaScript `Error` with the same message.
#[allow(dead_code)]
pub(crate) fn js_err(e: impl core::fmt::Display) -> JsValue {
    js_sys::Error::new(&e.to_string()).into()
}
