//! Options with a fixed set of names (a kernel, a beamformer, a motion
//! profile): each is one enum, and its names, its parsing, its printing and
//! the list of what it accepts all come from that one definition.
//!
//! A pipeline file is parsed into the enum when it is read (serde: an
//! unknown name is refused with the names it accepts and the line); a
//! command-line flag parses it with `clap::ValueEnum`, which lists the names
//! and their docs in `--help`; everything after uses the enum.

/// Defines an option enum: `choice! { /// doc  pub enum Kernel { /// doc  Auto = "auto", ... } }`.
/// Gives it serde (by name), `clap::ValueEnum` (the names and their docs in
/// `--help`), `FromStr` (an unknown name: `"x": use "a", "b" or "c"`),
/// `Display` (its name), `name()` and `NAMES`. Variants take doc comments
/// only.
#[macro_export]
macro_rules! choice {
    ($(#[$meta:meta])* $vis:vis enum $name:ident { $($(#[doc = $doc:literal])* $variant:ident = $text:literal),+ $(,)? }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
        $vis enum $name {
            $($(#[doc = $doc])* #[serde(rename = $text)] $variant),+
        }

        // The command line: names, the list in --help with each one's doc,
        // and the refusal of an unknown one, from the same definition.
        impl clap::ValueEnum for $name {
            fn value_variants<'a>() -> &'a [Self] {
                &[$($name::$variant),+]
            }

            fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
                Some(match self {
                    $($name::$variant => {
                        let help = concat!("" $(, $doc)*).trim();
                        let value = clap::builder::PossibleValue::new($text);
                        if help.is_empty() { value } else { value.help(help) }
                    }),+
                })
            }
        }

        impl $name {
            /// Every name it accepts, in the order documented.
            pub const NAMES: &'static [&'static str] = &[$($text),+];

            /// The name a pipeline file and the command line spell it with.
            pub fn name(self) -> &'static str {
                match self {
                    $($name::$variant => $text),+
                }
            }

            /// The names it accepts, as a sentence: `"a", "b" or "c"`.
            pub fn expected() -> String {
                $crate::choice::one_of(Self::NAMES)
            }
        }

        impl std::str::FromStr for $name {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                match s {
                    $($text => Ok($name::$variant),)+
                    other => Err(format!("{other:?}: use {}", Self::expected())),
                }
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

/// `"a", "b" or "c"`.
pub fn one_of(names: &[&str]) -> String {
    let quoted: Vec<String> = names.iter().map(|n| format!("{n:?}")).collect();
    match quoted.split_last() {
        None => String::new(),
        Some((last, [])) => last.clone(),
        Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
    }
}

#[cfg(test)]
mod tests {
    crate::choice! {
        /// A test option.
        pub enum Colour {
            /// The first.
            Red = "red",
            DarkBlue = "dark-blue",
            Green = "green",
        }
    }

    #[test]
    fn a_choice_parses_prints_and_refuses_by_its_names() {
        assert_eq!("dark-blue".parse::<Colour>(), Ok(Colour::DarkBlue));
        assert_eq!(Colour::DarkBlue.to_string(), "dark-blue");
        assert_eq!("blue".parse::<Colour>().unwrap_err(), r#""blue": use "red", "dark-blue" or "green""#);
        assert_eq!(Colour::NAMES.len(), 3);
        let listed: Vec<(String, Option<String>)> = <Colour as clap::ValueEnum>::value_variants()
            .iter()
            .map(|c| clap::ValueEnum::to_possible_value(c).unwrap())
            .map(|v| (v.get_name().to_string(), v.get_help().map(|h| h.to_string())))
            .collect();
        assert_eq!(listed[0], ("red".to_string(), Some("The first.".to_string())));
        assert_eq!(listed[1], ("dark-blue".to_string(), None), "no doc, no help");
        #[derive(serde::Deserialize, serde::Serialize, Debug)]
        struct S {
            c: Colour,
        }
        let s: S = toml::from_str("c = \"green\"").unwrap();
        assert_eq!(s.c, Colour::Green);
        assert_eq!(toml::to_string(&s).unwrap().trim(), "c = \"green\"");
        let e = toml::from_str::<S>("c = \"blue\"").unwrap_err().to_string();
        assert!(e.contains("red") && e.contains("dark-blue") && e.contains("line 1"), "{e}");
    }
}
