//! Evaluation protocols (`fram-eval --protocol`): the settle no-ops, the per-suite step limits,
//! the steps executed per predicted chunk and the render size of the LIBERO evaluations whose
//! numbers people compare with, as each project's own evaluation code sets them. Every episode
//! record carries its protocol, so a summary never mixes them silently.
use clap::ValueEnum;

/// A LIBERO evaluation protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Protocol {
    /// The paper's (§IV-A): 20 settle steps, 330/330/350/570 steps, whole H-step chunks,
    /// rendered at the training images' size.
    Fram,
    /// openpi's `examples/libero/main.py`: 10 settle steps, 220/280/300/520/400 steps, 5 steps
    /// per chunk (`replan_steps`), rendered at 256 and resized.
    Openpi,
    /// OpenVLA-OFT's `experiments/robot/libero/run_libero_eval.py`: 10 settle steps,
    /// 220/280/300/520/400 steps, 8 steps per chunk (`num_open_loop_steps`), rendered at 256.
    Oft,
    /// LeRobot's `envs/libero.py`: 10 settle steps, 280/280/300/520/400 steps, the policy's
    /// whole chunk (`n_action_steps`), rendered at 256.
    Lerobot,
}

impl Protocol {
    /// The name stored in records and summaries.
    pub fn name(self) -> &'static str {
        match self {
            Self::Fram => "fram",
            Self::Openpi => "openpi",
            Self::Oft => "oft",
            Self::Lerobot => "lerobot",
        }
    }

    /// No-op steps after the reset before the policy acts.
    pub fn settle_steps(self) -> usize {
        match self {
            Self::Fram => 20,
            Self::Openpi | Self::Oft | Self::Lerobot => 10,
        }
    }

    /// Policy steps allowed per episode in `suite` (after settling); `None` for suites the
    /// protocol does not list.
    pub fn max_steps(self, suite: &str) -> Option<usize> {
        let [spatial, object, goal, long, ninety] = match self {
            Self::Fram => [330, 330, 350, 570, 400],
            Self::Openpi | Self::Oft => [220, 280, 300, 520, 400],
            Self::Lerobot => [280, 280, 300, 520, 400],
        };
        Some(match suite {
            "libero_spatial" => spatial,
            "libero_object" => object,
            "libero_goal" => goal,
            "libero_10" => long,
            "libero_90" => ninety,
            _ => return None,
        })
    }

    /// Steps of each predicted chunk executed before observing again; `None`: the whole chunk.
    pub fn execute_steps(self) -> Option<usize> {
        match self {
            Self::Fram | Self::Lerobot => None,
            Self::Openpi => Some(5),
            Self::Oft => Some(8),
        }
    }

    /// The camera size the simulator renders at (the policy resizes to the model's); `None`:
    /// the size of the checkpoint's training images.
    pub fn render_size(self) -> Option<usize> {
        match self {
            Self::Fram => None,
            Self::Openpi | Self::Oft | Self::Lerobot => Some(256),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_step_limits() {
        assert_eq!(Protocol::Fram.max_steps("libero_spatial"), Some(330));
        assert_eq!(Protocol::Fram.max_steps("libero_object"), Some(330));
        assert_eq!(Protocol::Fram.max_steps("libero_goal"), Some(350));
        assert_eq!(Protocol::Fram.max_steps("libero_10"), Some(570));
    }

    #[test]
    fn presets_follow_each_projects_evaluation_code() {
        assert_eq!(Protocol::Openpi.max_steps("libero_spatial"), Some(220));
        assert_eq!(Protocol::Lerobot.max_steps("libero_spatial"), Some(280));
        assert_eq!(Protocol::Oft.max_steps("libero_goal"), Some(300));
        assert_eq!(Protocol::Oft.max_steps("libero_100"), None);
        assert_eq!(Protocol::Openpi.execute_steps(), Some(5));
        assert_eq!(Protocol::Oft.execute_steps(), Some(8));
        assert_eq!(Protocol::Lerobot.execute_steps(), None);
        assert_eq!(Protocol::Fram.settle_steps(), 20);
        assert_eq!(Protocol::Openpi.settle_steps(), 10);
        assert_eq!(Protocol::Fram.render_size(), None);
        assert_eq!(Protocol::Oft.render_size(), Some(256));
        for p in Protocol::value_variants() {
            let arg = p.to_possible_value().map(|v| v.get_name().to_string());
            assert_eq!(
                arg.as_deref(),
                Some(p.name()),
                "the CLI name is the stored name"
            );
        }
    }
}
