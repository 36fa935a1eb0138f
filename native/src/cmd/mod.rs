//! One module per subcommand.
pub mod args;
pub mod bc;
pub mod bench;
pub mod demos;
pub mod emd;
pub mod eval;
pub mod explore;
pub mod goals;
pub mod hand;
pub mod pipeline;
pub mod plan;
pub mod protocol;
pub mod render;
pub mod retarget;
pub mod sample;
pub mod table;
pub mod task;
pub mod train;
pub mod traj;
pub mod trajopt;

/// Helpers shared by the subcommands' tests.
#[cfg(test)]
pub(crate) mod testing {
    use dexdeform_core::io::trajectory::{Recorder, Source, Trajectory};
    use dexdeform_core::task::demo::Script;
    use dexdeform_core::task::{Env, TaskKind};

    /// The first `steps` steps of Folding demonstration `index` of `variant` in `env` (reset to
    /// `index`), recorded as `dexdeform demos` records them (a frame every 5th step).
    pub fn folding_demo(env: &mut Env<64>, variant: &str, index: u64, steps: usize) -> Trajectory {
        env.reset(index).unwrap();
        let script = Script::new(TaskKind::Folding, variant, env.hands(), index).unwrap();
        let mut rec = Recorder::new(env, variant, index, Source::Scripted, serde_json::json!({}), 5);
        for _ in 0..steps {
            let a = script.action(env);
            env.step(&a).unwrap();
            rec.record(env, &a);
        }
        rec.finish(env)
    }
}
