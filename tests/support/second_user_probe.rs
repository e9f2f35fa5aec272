//! second-user-probe: what another user's process can reach of a run
//! (tests/rollout.rs runs it as a second user). It tries to list the run's
//! private directory, open its shared-memory files, join its iceoryx2 and
//! open its services, and prints what it managed as one JSON object.

use iceoryx2::prelude::*;
use shm_schemas::run;
use std::fs::OpenOptions;

fn arg(name: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    let i = args.iter().position(|a| a == name).expect(name);
    args[i + 1].clone()
}

fn main() {
    let (run_id, dir, prefix) = (arg("--run-id"), arg("--dir"), arg("--prefix"));
    set_log_level(LogLevel::Fatal);
    let listed =
        std::fs::read_dir(&dir).is_ok() || std::fs::read_dir(format!("{dir}/iceoryx2")).is_ok();
    let (mut seen, mut opened) = (0, 0);
    for e in std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
    {
        if e.file_name().to_string_lossy().starts_with(&prefix) {
            seen += 1;
            opened += usize::from(OpenOptions::new().read(true).open(e.path()).is_ok());
            opened += usize::from(OpenOptions::new().write(true).open(e.path()).is_ok());
        }
    }
    let services = [
        run::meta_service(&run_id),
        run::hello_service(&run_id),
        run::actions_service(&run_id, 0),
    ];
    let mut joined = false;
    let mut reached = 0;
    // The run's own config, and iceoryx2's default one.
    let mut theirs = Config::default();
    theirs
        .global
        .set_root_path(&Path::new(format!("{dir}/iceoryx2/").as_bytes()).unwrap());
    theirs.global.prefix = FileName::new(prefix.as_bytes()).unwrap();
    for (k, config) in [theirs, Config::default()].iter().enumerate() {
        let Ok(node) = NodeBuilder::new().config(config).create::<ipc::Service>() else {
            continue;
        };
        joined |= k == 0;
        for s in &services {
            let name = ServiceName::new(s).unwrap();
            let pubsub = node
                .service_builder(&name)
                .publish_subscribe::<[u8]>()
                .open();
            let words = node
                .service_builder(&name)
                .publish_subscribe::<[u64]>()
                .open();
            reached += usize::from(pubsub.is_ok() || words.is_ok());
        }
    }
    println!(
        "{{\"listed\": {listed}, \"seen\": {seen}, \"opened\": {opened}, \"joined\": {joined}, \"reached\": {reached}}}"
    );
}
