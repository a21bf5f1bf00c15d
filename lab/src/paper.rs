//! The paper's published numbers, set beside ours in every table and report.

use ptn_tasks::TaskId;

/// Table 1 of the paper: (sample correlation mean, variance), PPN after 200k steps.
pub fn correlation(task: TaskId) -> (f64, f64) {
    match task {
        TaskId::Hopper => (0.937, 0.018),
        TaskId::Walker2d => (0.971, 0.017),
        TaskId::Swimmer => (0.945, 0.016),
        TaskId::HalfCheetah => (0.968, 0.018),
        TaskId::InvertedPendulum => (0.969, 0.008),
        TaskId::InvertedDoublePendulum => (0.971, 0.005),
        TaskId::Humanoid => (0.934, 0.022),
        TaskId::Ant => (0.972, 0.019),
    }
}

/// Table 2 of the paper: mean ± std for π-Q (b = 1, 2, 3, 5) then Q (b = 1, 2, 3, 5).
pub fn branching(task: TaskId) -> [(f64, f64); 8] {
    match task {
        TaskId::Hopper => [
            (2296.8, 403.6),
            (2784.4, 357.8),
            (2981.3, 306.7),
            (3083.5, 244.1),
            (2155.9, 343.9),
            (1763.0, 431.9),
            (1400.8, 423.5),
            (1103.4, 398.1),
        ],
        TaskId::Walker2d => [
            (3442.7, 182.0),
            (4080.3, 295.5),
            (4189.1, 355.9),
            (4253.8, 334.3),
            (3381.5, 378.3),
            (3539.7, 517.6),
            (3160.7, 743.5),
            (2722.8, 1033.0),
        ],
        TaskId::Swimmer => [
            (102.1, 28.4),
            (105.6, 29.2),
            (106.6, 29.2),
            (107.5, 29.2),
            (89.5, 35.1),
            (88.6, 34.4),
            (84.5, 32.0),
            (75.5, 30.9),
        ],
        TaskId::HalfCheetah => [
            (4082.1, 659.9),
            (4346.3, 649.1),
            (4459.8, 638.8),
            (4555.0, 643.6),
            (3435.8, 742.4),
            (3501.7, 748.2),
            (3526.3, 734.5),
            (3467.7, 741.1),
        ],
        TaskId::InvertedPendulum => [
            (1000.0, 0.0),
            (1000.0, 0.0),
            (1000.0, 0.0),
            (1000.0, 0.0),
            (995.2, 9.6),
            (998.7, 2.6),
            (998.6, 2.8),
            (998.2, 3.6),
        ],
        TaskId::InvertedDoublePendulum => [
            (6301.4, 299.8),
            (9347.6, 0.2),
            (9353.2, 0.2),
            (9356.9, 0.1),
            (6286.6, 308.4),
            (9244.3, 64.5),
            (9159.7, 225.1),
            (7929.4, 1498.2),
        ],
        TaskId::Ant => [
            (1730.3, 225.7),
            (2109.3, 329.7),
            (2183.2, 324.8),
            (2370.0, 371.3),
            (1946.4, 266.1),
            (2047.1, 202.7),
            (2078.5, 197.5),
            (2013.3, 279.1),
        ],
        TaskId::Humanoid => [
            (747.8, 280.7),
            (788.0, 355.6),
            (817.8, 410.5),
            (895.5, 566.3),
            (933.1, 432.9),
            (957.3, 449.2),
            (919.2, 345.9),
            (859.8, 272.9),
        ],
    }
}

/// Table 3 of the paper: model-free returns (no decision-time planning) at two training
/// depths: (PTN, PPN) at the first depth, then (PTN, PPN) at the second. The paper ran the
/// `-v2` tasks and gives no Table 3 row for Ant and Humanoid.
pub fn model_free(task: TaskId) -> Option<[(f64, f64); 4]> {
    Some(match task {
        TaskId::Hopper => [
            (1944.0, 258.5),
            (2191.6, 183.3),
            (1672.7, 457.5),
            (1752.3, 625.4),
        ],
        TaskId::Walker2d => [
            (2936.9, 893.2),
            (2808.4, 647.3),
            (3054.8, 434.0),
            (2565.9, 327.9),
        ],
        TaskId::Swimmer => [(89.4, 35.3), (73.3, 34.5), (80.3, 35.7), (57.5, 30.3)],
        TaskId::HalfCheetah => [
            (3439.8, 698.6),
            (3410.5, 840.9),
            (3638.9, 545.2),
            (3632.8, 819.0),
        ],
        TaskId::InvertedPendulum => [(971.7, 56.5), (979.6, 25.7), (1000.0, 0.0), (1000.0, 0.0)],
        TaskId::InvertedDoublePendulum => [
            (4332.6, 192.9),
            (3344.5, 234.4),
            (4360.2, 145.1),
            (3186.8, 87.7),
        ],
        TaskId::Ant | TaskId::Humanoid => return None,
    })
}
