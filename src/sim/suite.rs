//! The benchmark suites `fram-eval` runs, as the command line names them: each LIBERO suite,
//! `all` (the paper's four) and `plus` (LIBERO-Plus), with the LIBERO suites' task counts.
/// LIBERO suites and their task counts, in the paper's order (Spatial, Object, Goal, Long) then
/// LIBERO-90.
pub const SUITES: [(&str, usize); 5] = [
    ("libero_spatial", 10),
    ("libero_object", 10),
    ("libero_goal", 10),
    ("libero_10", 10),
    ("libero_90", 90),
];

/// A `--suite` value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Suite {
    #[value(name = "libero_spatial")]
    LiberoSpatial,
    #[value(name = "libero_object")]
    LiberoObject,
    #[value(name = "libero_goal")]
    LiberoGoal,
    #[value(name = "libero_10")]
    Libero10,
    #[value(name = "libero_90")]
    Libero90,
    /// The four LIBERO suites of the paper: Spatial, Object, Goal, Long.
    All,
    /// LIBERO-Plus.
    Plus,
}

impl Suite {
    /// The one LIBERO suite this names (`None` for `all` and `plus`).
    pub fn single(self) -> Option<&'static str> {
        let i = match self {
            Suite::LiberoSpatial => 0,
            Suite::LiberoObject => 1,
            Suite::LiberoGoal => 2,
            Suite::Libero10 => 3,
            Suite::Libero90 => 4,
            Suite::All | Suite::Plus => return None,
        };
        Some(SUITES[i].0)
    }

    /// The LIBERO suites to run (none for `plus`, whose tasks the simulator lists).
    pub fn libero_suites(self) -> Vec<&'static str> {
        match self {
            Suite::All => SUITES[..4].iter().map(|s| s.0).collect(),
            Suite::Plus => Vec::new(),
            s => s.single().into_iter().collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    #[test]
    fn command_line_names_are_the_suite_names() {
        for s in Suite::value_variants() {
            let name = s.to_possible_value().unwrap().get_name().to_string();
            match s.single() {
                Some(suite) => {
                    assert_eq!(name, suite);
                    assert_eq!(s.libero_suites(), [suite]);
                }
                None => assert!(name == "all" || name == "plus", "{name}"),
            }
        }
        assert_eq!(
            Suite::All.libero_suites(),
            [
                "libero_spatial",
                "libero_object",
                "libero_goal",
                "libero_10"
            ]
        );
        assert!(Suite::Plus.libero_suites().is_empty());
    }
}
