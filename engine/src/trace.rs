//! Intermediate stages of one forward pass, under the fixtures' names.

/// One named intermediate tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Stage {
    /// Fixture name: `features`, `tokens`, `encoded`, `action_tokens`,
    /// `actions_norm` or `actions`.
    pub name: &'static str,
    /// Shape, e.g. `[Hf, Wf, 512]` for `features`.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

/// Every traced stage of one forward pass, in pipeline order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trace {
    /// The stages in the order they were produced.
    pub stages: Vec<Stage>,
}

impl Trace {
    /// The names of the stages, in order (the model plan's).
    pub const NAMES: [&'static str; 6] = autograsp_loaders::plan::STAGE_NAMES;

    /// The stage called `name`, if traced.
    pub fn get(&self, name: &str) -> Option<&Stage> {
        self.stages.iter().find(|s| s.name == name)
    }

    /// Record a stage.
    pub fn push(&mut self, name: &'static str, shape: Vec<usize>, data: Vec<f32>) {
        self.stages.push(Stage { name, shape, data });
    }
}
