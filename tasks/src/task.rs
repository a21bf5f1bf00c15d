//! The benchmark's task names and the constants of each task's Gymnasium `*-v4` definition.

use std::fmt;
use std::str::FromStr;

/// One of the eight MuJoCo tasks the paper reports on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TaskId {
    Hopper,
    Walker2d,
    Swimmer,
    HalfCheetah,
    InvertedPendulum,
    InvertedDoublePendulum,
    Ant,
    Humanoid,
}

/// Every Gymnasium `*-v4` MuJoCo task ends its episodes after this many steps (`TimeLimit`).
pub const MAX_EPISODE_STEPS: usize = 1000;

impl TaskId {
    pub const ALL: [TaskId; 8] = [
        TaskId::Hopper,
        TaskId::Walker2d,
        TaskId::Swimmer,
        TaskId::HalfCheetah,
        TaskId::InvertedPendulum,
        TaskId::InvertedDoublePendulum,
        TaskId::Ant,
        TaskId::Humanoid,
    ];

    /// The name as Gymnasium spells it.
    pub fn name(self) -> &'static str {
        match self {
            TaskId::Hopper => "Hopper-v4",
            TaskId::Walker2d => "Walker2d-v4",
            TaskId::Swimmer => "Swimmer-v4",
            TaskId::HalfCheetah => "HalfCheetah-v4",
            TaskId::InvertedPendulum => "InvertedPendulum-v4",
            TaskId::InvertedDoublePendulum => "InvertedDoublePendulum-v4",
            TaskId::Ant => "Ant-v4",
            TaskId::Humanoid => "Humanoid-v4",
        }
    }

    /// Gymnasium's model file for the task.
    pub fn model_file(self) -> &'static str {
        match self {
            TaskId::Hopper => "hopper.xml",
            TaskId::Walker2d => "walker2d.xml",
            TaskId::Swimmer => "swimmer.xml",
            TaskId::HalfCheetah => "half_cheetah.xml",
            TaskId::InvertedPendulum => "inverted_pendulum.xml",
            TaskId::InvertedDoublePendulum => "inverted_double_pendulum.xml",
            TaskId::Ant => "ant.xml",
            TaskId::Humanoid => "humanoid.xml",
        }
    }

    /// Physics steps per environment step.
    pub fn frame_skip(self) -> usize {
        match self {
            TaskId::Hopper | TaskId::Walker2d | TaskId::Swimmer => 4,
            TaskId::InvertedPendulum => 2,
            TaskId::HalfCheetah
            | TaskId::InvertedDoublePendulum
            | TaskId::Ant
            | TaskId::Humanoid => 5,
        }
    }

    /// Length of the observation vector.
    pub fn obs_dim(self) -> usize {
        match self {
            TaskId::Hopper => 11,
            TaskId::Walker2d | TaskId::HalfCheetah => 17,
            TaskId::Swimmer => 8,
            TaskId::InvertedPendulum => 4,
            TaskId::InvertedDoublePendulum => 11,
            TaskId::Ant => 27,
            TaskId::Humanoid => 376,
        }
    }

    /// Length of the action vector (the model's actuators).
    pub fn act_dim(self) -> usize {
        match self {
            TaskId::InvertedPendulum | TaskId::InvertedDoublePendulum => 1,
            TaskId::Swimmer => 2,
            TaskId::Hopper => 3,
            TaskId::Walker2d | TaskId::HalfCheetah => 6,
            TaskId::Ant => 8,
            TaskId::Humanoid => 17,
        }
    }

    /// Whether the observation or reward reads forces that only `mj_rnePostConstraint` computes
    /// (`cfrc_ext`). Gymnasium calls it after every step; it changes no state, so tasks that do
    /// not read its outputs skip it.
    pub(crate) fn needs_constraint_forces(self) -> bool {
        matches!(self, TaskId::Humanoid)
    }
}

impl fmt::Display for TaskId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A task name that is not one of the eight.
#[derive(Debug, thiserror::Error)]
#[error("unknown task '{name}'; known tasks: {}", known_names())]
pub struct UnknownTask {
    pub name: String,
}

fn known_names() -> String {
    TaskId::ALL.map(TaskId::name).join(", ")
}

impl TaskId {
    /// A task by its Gymnasium name (a command-line value parser); the error lists the known
    /// ones.
    pub fn parse(name: &str) -> Result<TaskId, UnknownTask> {
        name.parse()
    }
}

impl FromStr for TaskId {
    type Err = UnknownTask;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        TaskId::ALL
            .into_iter()
            .find(|task| task.name() == name)
            .ok_or_else(|| UnknownTask {
                name: name.to_owned(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for task in TaskId::ALL {
            assert_eq!(task.name().parse::<TaskId>().unwrap(), task);
        }
    }

    #[test]
    fn unknown_name_lists_the_known_ones() {
        let err = "Hopper-v5".parse::<TaskId>().unwrap_err().to_string();
        assert!(err.contains("'Hopper-v5'"), "{err}");
        for task in TaskId::ALL {
            assert!(err.contains(task.name()), "{err} lacks {task}");
        }
        assert!(
            "hopper-v4".parse::<TaskId>().is_err(),
            "names are case-sensitive as in Gymnasium"
        );
    }
}
