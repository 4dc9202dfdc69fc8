//! `node_params!`, the table the node's own parameters are declared in (its rows are in
//! `specs`), in the manner of the cache knobs' `cache_knobs!`: from one row come the
//! settings field, its default, the parameter's name, description, range and when it may
//! change, its parsing in [`super::Settings::apply`], and for a knob of the action guard the
//! `gvla` flag.

/// Declares the node's own parameters, one row each:
///
/// ```text
/// path: Type = declared default, "name", When, range, parser, "description"
///     [, gvla gvla's default, gvla's range];
/// ```
///
/// - `path` is where the value goes: `field` is a field of `Settings` and `commands.field`
///   one of `CommandSettings`, both made here; a longer path (`preprocessing.pipeline`)
///   reaches into a struct of its own.
/// - The declared default is the parameter's value as `ros2 param get` shows it; the
///   field's default is that value, parsed.
/// - `parser(name, range, value)` makes the field's value from a parameter, or says why
///   not.
/// - `{range}` in the description stands for the range, `in [lo, hi]`.
/// - `gvla default, range`: a knob of the action guard, which `gvla replay` and `gvla sim
///   eval` take as the flag `--name` (with gvla's own default and range: the row's comment
///   says why they differ); it is a field of `GuardValues` too. Only a field of `Settings`
///   or of `CommandSettings` can be one.
///
/// Cross-field checks (the bounds in order, the cache knobs together) are `Settings::apply`'s.
macro_rules! node_params {
    // Sorts the rows by where their field lives: in Settings, in CommandSettings, in a
    // struct made elsewhere; and the guard's (fields of the first two) once more.
    (@split [$($top:tt)*] [$($commands:tt)*] [$($deep:tt)*] [$($guard:tt)*]
        {[commands . $field:ident] $docs:tt $ty:ty, $row:tt $(gvla $gvla:tt)?}
        $($rest:tt)*
    ) => {
        node_params!(@split [$($top)*] [$($commands)* {$field $docs $ty, $row}] [$($deep)*]
            [$($guard)* $({$field $ty, [commands . $field], $row, $gvla})?] $($rest)*);
    };
    (@split [$($top:tt)*] [$($commands:tt)*] [$($deep:tt)*] [$($guard:tt)*]
        {[$field:ident] $docs:tt $ty:ty, $row:tt $(gvla $gvla:tt)?}
        $($rest:tt)*
    ) => {
        node_params!(@split [$($top)* {$field $docs $ty, $row}] [$($commands)*] [$($deep)*]
            [$($guard)* $({$field $ty, [$field], $row, $gvla})?] $($rest)*);
    };
    (@split [$($top:tt)*] [$($commands:tt)*] [$($deep:tt)*] [$($guard:tt)*]
        {[$($path:ident).+] $docs:tt $ty:ty, $row:tt}
        $($rest:tt)*
    ) => {
        node_params!(@split [$($top)*] [$($commands)*] [$($deep)* {[$($path).+] $ty, $row}]
            [$($guard)*] $($rest)*);
    };
    (@split
        [$({$field:ident ($($doc:tt)*) $ty:ty, $row:tt})*]
        [$({$c_field:ident ($($c_doc:tt)*) $c_ty:ty, $c_row:tt})*]
        [$({[$($path:ident).+] $d_ty:ty, $d_row:tt})*]
        [$({
            $g_field:ident $g_ty:ty, [$($g_path:ident).+],
            (
                $g_name:literal, $_g_range:expr, $g_parse:path, $_g_default:expr,
                $g_description:literal
            ),
            ($g_gvla_default:expr, $g_gvla_range:expr)
        })*]
    ) => {
        /// Everything the parameters decide, typed.
        #[derive(Debug, Clone)]
        pub struct Settings {
            pub cache: CacheConfig,
            $($($doc)* pub $field: $ty,)*
            pub preprocessing: Preprocessing,
            pub commands: CommandSettings,
            /// LLM depth, once a model is loaded: layer parameters are checked against it.
            pub depth: Option<usize>,
        }

        /// What the node sends a controller, and the interlocks in front of it.
        #[derive(Debug, Clone)]
        pub struct CommandSettings {
            $($($c_doc)* pub $c_field: $c_ty,)*
            pub twist_scale: TwistScale,
        }

        impl Default for Settings {
            /// Every parameter's declared default.
            fn default() -> Self {
                let mut settings = Self {
                    cache: CacheConfig::default(),
                    $($field: declared!($row),)*
                    preprocessing: Preprocessing::default(),
                    commands: CommandSettings {
                        $($c_field: declared!($c_row),)*
                        twist_scale: TwistScale::default(),
                    },
                    depth: None,
                };
                $(settings.$($path).+ = {
                    let value: $d_ty = declared!($d_row);
                    value
                };)*
                settings
            }
        }

        /// The action guard's knobs, as the node's parameters or gvla's flags set them.
        #[derive(Debug, Clone, PartialEq)]
        pub struct GuardValues {
            $(pub $g_field: $g_ty,)*
        }

        impl Settings {
            /// The guard's knobs as the parameters set them.
            pub fn guard_values(&self) -> GuardValues {
                GuardValues {
                    $($g_field: self.$($g_path).+.clone(),)*
                }
            }
        }

        impl GuardValues {
            /// gvla's defaults.
            pub fn gvla_default() -> Self {
                Self {
                    $($g_field: declared!(($g_name, $g_gvla_range, $g_parse, $g_gvla_default)),)*
                }
            }

            /// Sets the knob `name` from a flag's value, within gvla's range.
            pub fn set(&mut self, name: &str, v: &ParameterValue) -> Result<(), String> {
                match name {
                    $($g_name => self.$g_field = $g_parse($g_name, $g_gvla_range, v)?,)*
                    other => return Err(format!("unknown guard knob {other:?}")),
                }
                Ok(())
            }
        }

        /// The guard's knobs as gvla's flags.
        pub const GUARD: &[GuardFlag] = &[$(GuardFlag {
            name: $g_name,
            description: $g_description,
            range: $g_gvla_range,
            default: || $g_gvla_default,
        }),*];
    };
    ($(
        $(#[$doc:meta])*
        $($path:ident).+ : $ty:ty = $default:expr,
        $name:literal, $when:ident, $range:expr, $parse:path, $description:literal
        $(, gvla $gvla_default:expr, $gvla_range:expr)?;
    )+) => {
        const OWN: &[Own] = &[$(Own {
            name: $name,
            description: $description,
            when: When::$when,
            range: $range,
            default: || $default,
        }),+];

        impl Settings {
            /// Applies one of the node's own parameters, unchecked against the others.
            pub(super) fn apply_own(
                &mut self,
                name: &str,
                v: &ParameterValue,
            ) -> Result<(), String> {
                match name {
                    $($name => self.$($path).+ = $parse($name, $range, v)?,)+
                    other => return Err(format!("unknown parameter {other:?}")),
                }
                Ok(())
            }
        }

        node_params!(@split [] [] [] [] $({
            [$($path).+] ($(#[$doc])*) $ty,
            ($name, $range, $parse, $default, $description)
            $(gvla ($gvla_default, $gvla_range))?
        })+);
    };
}

/// A row's default, parsed as the row parses any value.
macro_rules! declared {
    (($name:literal, $range:expr, $parse:path, $default:expr $(, $_description:literal)?)) => {
        $parse($name, $range, &$default).unwrap_or_else(|e| panic!("the default of {}: {e}", $name))
    };
}

pub(super) use {declared, node_params};
