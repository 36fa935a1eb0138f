//! The six DexDeform tasks as data: objects, materials, gravity, hands and horizons, from the
//! original's `mpm/assets/env_cfgs/*.yml` (docs/reference.md "Tasks").

use crate::sampling::Solid;

/// Which task.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    /// Fold a thin wrapper toward one of four directions with the right hand.
    Folding,
    /// Grasp a ball, put it onto a rope and wrap the rope over it.
    Wrap,
    /// Flip a wrapper in the air with a fixed-base hand.
    Flip,
    /// Two hands pinch and push a wrapper into a bun.
    Bun,
    /// Two hands lift one rope over the other and bend it.
    Rope,
    /// Two hands fold a wrapper into a dumpling.
    Dumpling,
}

/// Which hands a task uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum HandMode {
    /// The right hand alone (`mode: rh`).
    Right,
    /// Both hands (`mode: dual`).
    Dual,
}

/// One object of a scene: a solid filled with particles that share an object id.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObjectSpec {
    /// Initial shape.
    pub solid: Solid,
    /// Number of particles.
    pub particles: usize,
}

/// Everything that defines a task apart from the hands' kinematics.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TaskSpec {
    /// Which task.
    pub kind: TaskKind,
    /// Objects in the scene; object id = index.
    pub objects: &'static [ObjectSpec],
    /// Young's modulus E (Pa in sim units).
    pub youngs_modulus: f32,
    /// Poisson ratio ν.
    pub poisson_ratio: f32,
    /// von Mises yield stress τ_Y.
    pub yield_stress: f32,
    /// Gravity as written in the task file (the simulator multiplies it by 30).
    pub gravity: [f32; 3],
    /// Ground friction (≥ 99 means a sticky floor).
    pub ground_friction: f32,
    /// Hand–object friction μ.
    pub hand_friction: f32,
    /// Which hands.
    pub hands: HandMode,
    /// Hand geometry scale.
    pub hand_scale: f32,
    /// Fixed-base hand (20-D actions).
    pub fixed_base: bool,
    /// Episode length in environment steps.
    pub horizon: usize,
}

/// The wrapper of Folding, Bun and Dumpling: cylinder r 0.16, h 0.01 at (0.5, 0.061875, 0.6).
const WRAPPER: Solid = Solid::Cylinder { center: [0.5, 0.061875, 0.6], radius: 0.16, half_height: 0.01 };
const WRAPPER_OBJECTS: &[ObjectSpec] = &[ObjectSpec { solid: WRAPPER, particles: 10_000 }];
// Flip's yml sets n_particles 5000 (docs/reference.md "Tasks" lists 10k; we follow the task file).
const FLIP_OBJECTS: &[ObjectSpec] = &[ObjectSpec {
    solid: Solid::Cylinder { center: [0.5, 0.38, 0.6], radius: 0.1, half_height: 0.003 },
    particles: 5_000,
}];
const ROPE_OBJECTS: &[ObjectSpec] = &[
    ObjectSpec {
        solid: Solid::Box { center: [0.5, 0.076875, 0.42], size: [0.7, 0.05, 0.05] },
        particles: 10_000,
    },
    ObjectSpec {
        solid: Solid::Box { center: [0.5, 0.076875, 0.58], size: [0.7, 0.05, 0.05] },
        particles: 10_000,
    },
];
const WRAP_OBJECTS: &[ObjectSpec] = &[
    ObjectSpec {
        solid: Solid::Box { center: [0.5, 0.0768, 0.6], size: [0.7, 0.05, 0.1] },
        particles: 10_000,
    },
    ObjectSpec { solid: Solid::Sphere { center: [0.5, 0.12768, 0.3], radius: 0.06 }, particles: 3_333 },
];

impl TaskKind {
    /// All tasks, in the paper's table order.
    pub const ALL: [TaskKind; 6] = [
        TaskKind::Folding,
        TaskKind::Rope,
        TaskKind::Bun,
        TaskKind::Dumpling,
        TaskKind::Wrap,
        TaskKind::Flip,
    ];

    /// Lower-case name as used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Folding => "folding",
            TaskKind::Wrap => "wrap",
            TaskKind::Flip => "flip",
            TaskKind::Bun => "bun",
            TaskKind::Rope => "rope",
            TaskKind::Dumpling => "dumpling",
        }
    }

    /// Parse a lower-case task name.
    pub fn from_name(name: &str) -> Option<TaskKind> {
        TaskKind::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Variants of the task (Folding has four directions; the others one, "default").
    pub fn variants(self) -> &'static [&'static str] {
        match self {
            TaskKind::Folding => &["front", "back", "left", "right"],
            _ => &["default"],
        }
    }

    /// The task's specification.
    pub fn spec(self) -> TaskSpec {
        let base = TaskSpec {
            kind: self,
            objects: WRAPPER_OBJECTS,
            youngs_modulus: 4000.0,
            poisson_ratio: 0.2,
            yield_stress: 250.0,
            gravity: [0.0, -10.0, 0.0],
            ground_friction: 500.0,
            hand_friction: 0.9,
            hands: HandMode::Right,
            hand_scale: 2.5,
            fixed_base: false,
            horizon: 250,
        };
        match self {
            TaskKind::Folding => base,
            TaskKind::Bun => {
                TaskSpec { youngs_modulus: 40_000.0, yield_stress: 100.0, hands: HandMode::Dual, ..base }
            }
            TaskKind::Dumpling => TaskSpec { youngs_modulus: 40_000.0, hands: HandMode::Dual, ..base },
            TaskKind::Flip => TaskSpec {
                objects: FLIP_OBJECTS,
                yield_stress: 130.0,
                gravity: [0.0, -3.0, 0.0],
                hand_friction: 0.5,
                fixed_base: true,
                horizon: 500,
                ..base
            },
            TaskKind::Rope => {
                TaskSpec { objects: ROPE_OBJECTS, hands: HandMode::Dual, hand_scale: 2.0, ..base }
            }
            TaskKind::Wrap => TaskSpec {
                objects: WRAP_OBJECTS,
                yield_stress: 200.0,
                gravity: [0.0, -5.0, 0.0],
                hand_scale: 2.0,
                horizon: 500,
                ..base
            },
        }
    }
}

impl TaskSpec {
    /// Number of hands.
    pub fn hand_count(&self) -> usize {
        match self.hands {
            HandMode::Right => 1,
            HandMode::Dual => 2,
        }
    }

    /// Action dimension: 26 per movable-base hand, 20 per fixed-base hand.
    pub fn action_dim(&self) -> usize {
        self.hand_count() * if self.fixed_base { 20 } else { 26 }
    }

    /// Total particle count.
    pub fn particle_count(&self) -> usize {
        self.objects.iter().map(|o| o.particles).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_sizes_and_counts_match_the_paper() {
        assert_eq!(TaskKind::Folding.spec().action_dim(), 26);
        assert_eq!(TaskKind::Flip.spec().action_dim(), 20);
        for t in [TaskKind::Bun, TaskKind::Rope, TaskKind::Dumpling] {
            assert_eq!(t.spec().action_dim(), 52, "{t:?}");
        }
        assert_eq!(TaskKind::Rope.spec().particle_count(), 20_000);
        assert_eq!(TaskKind::Wrap.spec().particle_count(), 13_333);
        assert_eq!(TaskKind::Folding.variants().len(), 4);
        for t in TaskKind::ALL {
            assert_eq!(TaskKind::from_name(t.name()), Some(t));
            assert!(matches!(t.spec().horizon, 250 | 500));
        }
    }
}
