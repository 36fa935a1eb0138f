//! The `--task` and `--variant` flags, one grammar for every command that takes them: clap parses the
//! task once into a [`TaskKind`] (an unknown name is refused with the list of tasks), and a variant is
//! checked against the task's [`TaskKind::variants`] (an unknown one is refused with the task's list).

use anyhow::Result;
use clap::builder::PossibleValue;
use dexdeform_core::task::TaskKind;

/// A task on the command line: one of [`TaskKind::ALL`], spelled as its [`TaskKind::name`]
/// (`folding`, `rope`, `bun`, `dumpling`, `wrap`, `flip`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Task(pub TaskKind);

/// Every task, in [`TaskKind::ALL`]'s order (the paper's table order).
static TASKS: [Task; TaskKind::ALL.len()] = {
    let mut out = [Task(TaskKind::Folding); TaskKind::ALL.len()];
    let mut i = 0;
    while i < out.len() {
        out[i] = Task(TaskKind::ALL[i]);
        i += 1;
    }
    out
};

impl clap::ValueEnum for Task {
    fn value_variants<'a>() -> &'a [Self] {
        &TASKS
    }

    fn to_possible_value(&self) -> Option<PossibleValue> {
        Some(PossibleValue::new(self.0.name()))
    }
}

impl From<TaskKind> for Task {
    fn from(kind: TaskKind) -> Self {
        Task(kind)
    }
}

/// `--task`, required: for the commands that take no `--variant`.
#[derive(clap::Args, Clone, Copy, Debug, PartialEq, Eq)]
pub struct TaskArgs {
    /// Task.
    #[arg(long, value_enum)]
    pub task: Task,
}

impl TaskArgs {
    /// The task.
    pub fn kind(&self) -> TaskKind {
        self.task.0
    }
}

impl From<TaskKind> for TaskArgs {
    fn from(kind: TaskKind) -> Self {
        TaskArgs { task: Task(kind) }
    }
}

/// `--task` (required) and `--variant`.
#[derive(clap::Args, Clone, Debug, PartialEq, Eq)]
pub struct TaskVariantArgs {
    /// Task.
    #[arg(long, value_enum)]
    pub task: Task,
    /// Variant of the task (folding: front, back, left or right; the other tasks: default). When
    /// omitted: the task's first (`demos`: every variant).
    #[arg(long)]
    pub variant: Option<String>,
}

impl TaskVariantArgs {
    /// `kind` with `variant` (unchecked until [`Self::variant`] is called).
    pub fn new(kind: TaskKind, variant: Option<String>) -> Self {
        TaskVariantArgs { task: Task(kind), variant }
    }

    /// The task.
    pub fn kind(&self) -> TaskKind {
        self.task.0
    }

    /// The variant asked for, checked against the task's; `None` when none was given.
    pub fn variant(&self) -> Result<Option<&'static str>> {
        self.variant.as_deref().map(|v| variant_of(self.kind(), v)).transpose()
    }

    /// The variant asked for, else the task's first.
    pub fn variant_or_first(&self) -> Result<&'static str> {
        Ok(self.variant()?.unwrap_or(self.kind().variants()[0]))
    }
}

/// `variant` as one of `kind`'s variants, or an error naming the valid ones.
pub fn variant_of(kind: TaskKind, variant: &str) -> Result<&'static str> {
    kind.variants().iter().copied().find(|v| *v == variant).ok_or_else(|| {
        anyhow::anyhow!(
            "--variant: task {} has no variant {variant:?} (variants: {})",
            kind.name(),
            kind.variants().join(", ")
        )
    })
}
