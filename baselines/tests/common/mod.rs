//! Helpers shared by the closed-loop tests.

use confmerge_baselines::{missed_target, MergePolicy};
use confmerge_env::{CavLane, MergeRecord, World};

/// Runs `policy` until the merge record settles or the CAV leaves the ramp; returns the merge
/// record (if any) and the number of missed targets.
pub fn run_counting_misses(world: &mut World, policy: &mut dyn MergePolicy) -> (Option<MergeRecord>, usize) {
    policy.reset(&world.traffic());
    let mut missed = 0;
    for _ in 0..world.config().max_steps() {
        let cmd = policy.act(&world.traffic(), policy.privileged().then_some(&*world));
        let before = world.cav();
        world.step(cmd.accel, cmd.merge);
        missed += missed_target(&cmd, &before, &world.cav(), world.candidates(), world.merge_record()) as usize;
        if world.merge_record().is_some_and(|r| r.settled) || world.cav().lane == CavLane::Exited {
            break;
        }
    }
    (world.merge_record(), missed)
}
