//! `as_str` and `FromStr` for enums that the parameters, the CLI and the reports name in
//! snake case, written once.

macro_rules! snake_case_from_str {
    ($ty:ty, $what:literal, $($name:literal => $variant:path),+) => {
        impl $ty {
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
