//! `as_str` and `FromStr` for enums that the parameters, the CLI and the reports name in
//! snake case, and the lookup of presets by name, written once.

macro_rules! snake_case_from_str {
    ($ty:ty, $what:literal, $($name:literal => $variant:path),+) => {
        impl $ty {
            /// Every name, in declaration order.
            pub const NAMES: &'static [&'static str] = &[$($name),+];

            pub fn as_str(&self) -> &'static str {
                match self {
                    $($variant => $name,)+
                }
            }
        }

        impl std::str::FromStr for $ty {
            type Err = anyhow::Error;
            fn from_str(s: &str) -> anyhow::Result<Self> {
                match s {
                    $($name => Ok($variant),)+
                    other => anyhow::bail!(
                        "unknown {} {other:?} (expected {})",
                        $what,
                        [$($name),+].join(" or ")
                    ),
                }
            }
        }
    };
}

/// The item of a table named `name`, or an error listing the names there are.
pub(crate) fn by_name<T>(
    items: &'static [T],
    name: &str,
    name_of: impl Fn(&T) -> &str,
    what: &str,
) -> anyhow::Result<&'static T> {
    match items.iter().find(|item| name_of(item) == name) {
        Some(item) => Ok(item),
        None => anyhow::bail!(
            "unknown {what} {name:?} (known: {})",
            items.iter().map(&name_of).collect::<Vec<_>>().join(", ")
        ),
    }
}
