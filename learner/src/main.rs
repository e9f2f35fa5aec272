//! learner: will train the shared policy with PPO from the observations in
//! shared memory and publish weights (a later issue). Until then it refuses
//! to run rather than pretend.

fn main() -> std::process::ExitCode {
    eprintln!("learner: PPO training is not built yet; use `skyfleet eval` for the baselines");
    std::process::ExitCode::from(2)
}
