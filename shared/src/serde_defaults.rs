//! The defaults and skip tests that config and spec fields name in their serde attributes
//! (`#[serde(default = "one", skip_serializing_if = "is_zero")]`), one generic copy of each.

/// Whether `v` is its type's default (0 for numbers): a field left out when it is.
pub fn is_zero<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

/// Whether `v` is 1.
pub fn is_one<T: PartialEq + From<u8>>(v: &T) -> bool {
    *v == T::from(1)
}

/// 1.
pub fn one<T: From<u8>>() -> T {
    T::from(1)
}

/// 10.
pub fn ten<T: From<u8>>() -> T {
    T::from(10)
}

/// 0.5.
pub fn half<T: From<f32>>() -> T {
    T::from(0.5)
}
