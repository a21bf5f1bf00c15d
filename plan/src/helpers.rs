//! Threads kept beside an agent to plan blocks of a large call's rows while the calling
//! thread plans the first. A thread started for each block cost its start, its exit and the
//! caller's wake-up from the join, tens of microseconds each under a hypervisor; and Linux
//! places a new thread by load, so one started beside a caller still at work mostly queued
//! on the caller's own CPU (docs/benchmarks.md). A kept thread woken from its sleep is
//! placed on an idle CPU.

use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use ptn_model::handoff::receive;
use ptn_model::implicit::ImplicitModel;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::planner::{Plan, Search, TreeParams};

/// One block of a call's rows, planned with its own noise stream.
pub struct Block {
    /// Normalised observations, row-major.
    pub obs: Vec<f32>,
    pub rows: usize,
    pub params: TreeParams,
    pub seed: u64,
}

impl Block {
    /// Plans the block with `search`'s buffers.
    pub fn plan(&self, model: &ImplicitModel, search: &mut Search) -> Plan {
        plan_block(model, search, &self.obs, self.rows, &self.params, self.seed)
    }
}

/// Plans `rows` normalised observations with the noise stream of `seed`, in `search`'s
/// buffers: what a helper does with a [`Block`], and the caller with its own rows.
pub fn plan_block(
    model: &ImplicitModel,
    search: &mut Search,
    obs: &[f32],
    rows: usize,
    params: &TreeParams,
    seed: u64,
) -> Plan {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    search.plan(model, obs, rows, params, &mut |z| {
        crate::agent::fill_normal(&mut rng, z)
    })
}

/// The planning threads of one agent's model; those not lent to a call wait here.
pub struct PlanningHelpers {
    model: Arc<ImplicitModel>,
    /// The CPU's cores, read once: the standard library reads cgroup files for it.
    cores: usize,
    idle: Mutex<Vec<Helper>>,
}

/// A thread that plans the blocks sent to it, one at a time, until its sender is dropped.
pub struct Helper {
    blocks: mpsc::Sender<Block>,
    plans: mpsc::Receiver<Plan>,
}

impl PlanningHelpers {
    pub fn new(model: Arc<ImplicitModel>) -> PlanningHelpers {
        PlanningHelpers {
            model,
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            idle: Mutex::new(Vec::new()),
        }
    }

    pub fn model(&self) -> &ImplicitModel {
        &self.model
    }

    /// How many threads a call may plan on at once.
    pub fn cores(&self) -> usize {
        self.cores
    }

    /// `count` helpers for one call: idle ones first, new ones for the rest (calls at once
    /// each get their own).
    pub fn lend(&self, count: usize) -> Vec<Helper> {
        let mut lent: Vec<Helper> = {
            let mut idle = self.idle.lock().expect("planning helpers");
            let keep = idle.len().saturating_sub(count);
            idle.split_off(keep)
        };
        while lent.len() < count {
            lent.push(Helper::start(self.model.clone()));
        }
        lent
    }

    /// Takes back a call's helpers, keeping as many idle as the CPU has cores (more were
    /// started only for calls at once; theirs end when dropped).
    pub fn give_back(&self, helpers: Vec<Helper>) {
        let mut idle = self.idle.lock().expect("planning helpers");
        idle.extend(helpers);
        idle.truncate(self.cores);
    }
}

impl Helper {
    fn start(model: Arc<ImplicitModel>) -> Helper {
        let (blocks, inbox) = mpsc::channel::<Block>();
        let (outbox, plans) = mpsc::channel();
        std::thread::Builder::new()
            .name("plan-helper".into())
            .spawn(move || {
                let mut search = Search::default();
                // Sleeps between blocks rather than polling: a served call's round trip
                // follows each block, and a helper spinning through it took a core from the
                // gRPC threads (docs/benchmarks.md).
                while let Ok(block) = inbox.recv() {
                    if outbox.send(block.plan(&model, &mut search)).is_err() {
                        break;
                    }
                }
            })
            .expect("starting a planning thread");
        Helper { blocks, plans }
    }

    /// Hands the helper a block; [`Helper::finish`] waits for its plan.
    pub fn send(&self, block: Block) {
        // A helper thread ends only with its sender, or by panicking: then `finish` says so.
        let _ = self.blocks.send(block);
    }

    /// The plan of the block sent last.
    pub fn finish(&self) -> Plan {
        receive(&self.plans).expect("a planning thread stopped")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::Backup;
    use ptn_model::networks::TreeNet;
    use tch::{Device, nn::VarStore};

    fn idle(helpers: &PlanningHelpers) -> usize {
        helpers.idle.lock().unwrap().len()
    }

    fn model() -> Arc<ImplicitModel> {
        let vs = VarStore::new(Device::Cpu);
        let _net = TreeNet::new(&vs.root(), 11, 3, 64, 32);
        Arc::new(ImplicitModel::from_vars(&vs).unwrap())
    }

    fn params() -> TreeParams {
        TreeParams {
            depth: 2,
            branches: 5,
            lambda: 0.95,
            delta: 0.0,
            gamma: 0.99,
            backup: Backup::PiQ,
        }
    }

    #[test]
    fn helpers_plan_as_the_caller_would_and_are_kept_for_later_calls() {
        let helpers = PlanningHelpers::new(model());
        let params = params();
        let block = |seed| Block {
            obs: (0..4 * 11).map(|i| (i as f32 * 0.37).sin() * 2.0).collect(),
            rows: 4,
            params,
            seed,
        };
        let want = block(9).plan(helpers.model(), &mut Search::default());
        assert_eq!(want.actions.len(), 4 * 3);
        let other_seed = block(10).plan(helpers.model(), &mut Search::default());
        assert_ne!(
            want.root_actions, other_seed.root_actions,
            "the seed draws the branches"
        );

        // Two calls at once: each gets helpers of its own, started for it.
        let (first, second) = (helpers.lend(2), helpers.lend(1));
        assert_eq!(idle(&helpers), 0);
        for helper in first.iter().chain(&second) {
            helper.send(block(9));
        }
        for helper in first.iter().chain(&second) {
            let got = helper.finish();
            assert_eq!(got.actions, want.actions, "a helper plans as the caller");
            assert_eq!(got.root_actions, want.root_actions);
            assert_eq!(got.root_values, want.root_values);
        }
        helpers.give_back(first);
        helpers.give_back(second);
        assert_eq!(
            idle(&helpers),
            3.min(helpers.cores()),
            "no more kept than cores"
        );

        // A later call takes kept helpers, which still plan, the next block and the one after.
        let kept = idle(&helpers);
        let lent = helpers.lend(1);
        assert_eq!(
            idle(&helpers),
            kept - 1,
            "an idle helper was lent, none started"
        );
        for seed in [9, 10] {
            lent[0].send(block(seed));
            let got = lent[0].finish();
            let want = if seed == 9 { &want } else { &other_seed };
            assert_eq!(&got.actions, &want.actions, "seed {seed}");
        }
        helpers.give_back(lent);
        assert_eq!(idle(&helpers), kept);
    }

    #[test]
    fn helper_threads_end_with_their_agent() {
        // Each helper thread holds the model: once every thread has ended, none does.
        let model = model();
        let held = Arc::downgrade(&model);
        let helpers = PlanningHelpers::new(model);
        let lent = helpers.lend(3);
        for helper in &lent {
            helper.send(Block {
                obs: vec![0.5; 11],
                rows: 1,
                params: params(),
                seed: 1,
            });
            assert_eq!(helper.finish().actions.len(), 3);
        }
        helpers.give_back(lent);
        drop(helpers);
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while held.upgrade().is_some() {
            assert!(
                std::time::Instant::now() < deadline,
                "planning threads outlived their agent"
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    }
}
