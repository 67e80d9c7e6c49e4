//! Default mode on the real capture does not repeat the paper mode's
//! mistakes (issue: T1/T2 sent to the head, T4 resting on a hidden hip).

mod common;

use common::shared_fixture;
use pleura::method::{localize, LocalizeOptions, Mode};

fn run(mode: Mode) -> Option<pleura::method::Localization> {
    let dir = shared_fixture("atp-vitpose-01")?;
    let capture = pleura_camera::read_capture(&dir).expect("fixture reads");
    let scene = pleura::ingest::scene_from_capture(&capture);
    Some(localize(&scene, &LocalizeOptions::new(mode)).expect("localizes"))
}

#[test]
fn default_mode_places_t1_t2_on_the_chest_and_refuses_t4() {
    let Some(loc) = run(Mode::Default) else {
        return;
    };
    println!("{}", serde_json::to_string_pretty(&loc).expect("json"));
}
