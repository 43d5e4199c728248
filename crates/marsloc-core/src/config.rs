//! Configs that are checked once: [`Valid`] holds a value its
//! [`Validate::validate`] accepted, so a function taking `&Valid<T>` never
//! sees, and never re-checks, an invalid `T`. Parse, apply overrides, then
//! wrap: the one place a config is checked.

use serde::de::{DeserializeOwned, IntoDeserializer};
use std::ops::Deref;

/// A config that can say whether its fields agree with each other.
pub trait Validate {
    /// Why a value is invalid.
    type Error;
    /// Checks every field against the others.
    fn validate(&self) -> Result<(), Self::Error>;
}

/// A `T` that passed [`Validate::validate`]; read it through `Deref`, and
/// change it only by taking it out ([`Valid::into_inner`]) and checking the
/// result again.
#[derive(Debug, Clone, PartialEq)]
pub struct Valid<T>(T);

impl<T: Validate> Valid<T> {
    /// Checks `value` and wraps it.
    pub fn new(value: T) -> Result<Self, T::Error> {
        value.validate()?;
        Ok(Valid(value))
    }
}

impl<T> Valid<T> {
    /// The value, to change and check again.
    pub fn into_inner(self) -> T {
        self.0
    }
}

impl<T> Deref for Valid<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.0
    }
}

impl<T: serde::Serialize> serde::Serialize for Valid<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.0.serialize(s)
    }
}

/// Reads a unit enum from its config spelling (`"wmse"`, `"adam"`): the
/// names serde gives its variants, so a command-line flag and a TOML key
/// accept the same words. The error lists the accepted ones.
pub fn variant_from_str<T: DeserializeOwned>(text: &str) -> Result<T, String> {
    T::deserialize(text.into_deserializer()).map_err(|e: serde::de::value::Error| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, serde::Deserialize)]
    #[serde(rename_all = "lowercase")]
    enum Colour {
        Red,
        DarkBlue,
    }

    #[derive(Debug)]
    struct Positive(i32);
    impl Validate for Positive {
        type Error = String;
        fn validate(&self) -> Result<(), String> {
            if self.0 > 0 {
                Ok(())
            } else {
                Err(format!("{} is not positive", self.0))
            }
        }
    }

    #[test]
    fn only_a_checked_value_is_wrapped() {
        assert_eq!(Valid::new(Positive(3)).map(|v| v.0.0).ok(), Some(3));
        assert_eq!(
            Valid::new(Positive(0)).err().as_deref(),
            Some("0 is not positive")
        );
    }

    #[test]
    fn variants_read_by_their_config_names() {
        assert_eq!(variant_from_str::<Colour>("red"), Ok(Colour::Red));
        assert_eq!(variant_from_str::<Colour>("darkblue"), Ok(Colour::DarkBlue));
        let e = variant_from_str::<Colour>("green").unwrap_err();
        assert!(e.contains("`red`") && e.contains("`darkblue`"), "{e}");
    }
}
