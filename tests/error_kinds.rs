//! Errors a caller can match: a refused batch carries the largest that fits, a frame's error its
//! index and cause, an ego status the limit it broke, a bad name what was accepted.

mod common;

use common::cli::root;
use dsup_wgpu::augment::rotation::window_start;
use dsup_wgpu::{
    BackendChoice, EgoStatus, Engine, Error, Frame, FrameImages, Planner, PlannerOptions, RgbImage,
    Size, StatusError,
};

fn engine() -> Engine {
    Engine::new(&Default::default()).expect("a wgpu adapter (install lavapipe)")
}

fn load(engine: &Engine, batch: usize) -> Result<Planner, Error> {
    let opts = PlannerOptions {
        batch,
        ..Default::default()
    };
    Planner::load(engine, &root().join("weights/demo.safetensors"), &opts)
}

fn frame(velocity: [f32; 2]) -> Frame {
    let image = RgbImage::new(512, 128, vec![90; 512 * 128 * 3]).expect("image");
    Frame {
        images: FrameImages::Stitched(image),
        status: EgoStatus {
            driving_command: [0.0, 1.0, 0.0, 0.0],
            velocity,
            acceleration: [0.0, 0.0],
        },
    }
}

#[test]
fn a_refused_batch_says_what_fits() {
    let engine = engine();
    match load(&engine, 100_000) {
        Err(Error::BatchTooLarge {
            requested, largest, ..
        }) => {
            assert_eq!(requested, 100_000);
            assert!((1..100_000).contains(&largest), "{largest}");
        }
        other => panic!("{:?}", other.err()),
    }
    assert!(matches!(load(&engine, 0), Err(Error::Usage(_))));
}

#[test]
fn a_bad_frame_is_named_with_its_cause() {
    let engine = engine();
    let planner = load(&engine, 2).expect("the demo model");
    let frames = [frame([5.0, 0.0]), frame([500.0, 0.0])];
    let result = planner.plan(&frames);
    // A report that walks the error's sources says the cause once.
    if let Err(e) = &result {
        let mut report = e.to_string();
        let mut next = std::error::Error::source(e);
        while let Some(s) = next {
            report = format!("{report}: {s}");
            next = s.source();
        }
        assert_eq!(report.matches("velocity").count(), 1, "{report}");
    }
    match result {
        Err(Error::Frame { index, cause }) => {
            assert_eq!(index, 1);
            match *cause {
                Error::Status(StatusError::Speed { speed, max, .. }) => {
                    assert_eq!((speed, max), (500.0, EgoStatus::MAX_SPEED))
                }
                other => panic!("{other:?}"),
            }
        }
        other => panic!("{:?}", other.err()),
    }
    let too_many = [frame([5.0, 0.0]), frame([5.0, 0.0]), frame([5.0, 0.0])];
    let pending = planner.submit(&too_many);
    assert!(
        matches!(pending, Err(Error::FrameCount { given: 3, batch: 2 })),
        "{:?}",
        pending.err()
    );
}

#[test]
fn inputs_and_names_fail_by_cause() {
    assert!(matches!(
        RgbImage::new(4, 4, vec![0; 7]),
        Err(Error::Image { .. })
    ));
    match "vulcan".parse::<BackendChoice>() {
        Err(Error::UnknownName { what, value, .. }) => {
            assert_eq!((what, value.as_str()), ("backend", "vulcan"))
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        "2048by512".parse::<Size>(),
        Err(Error::UnknownName { what: "size", .. })
    ));
    match window_start(120.0) {
        Err(Error::RotationOutOfRange { angle_deg, max_deg }) => {
            assert_eq!(angle_deg, 120.0);
            assert!(max_deg > 0.0 && max_deg < 120.0)
        }
        other => panic!("{other:?}"),
    }
}
