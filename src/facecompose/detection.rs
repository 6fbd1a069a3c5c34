//! Face detection off the streaming thread: the element hands a copy of the luma to a
//! worker thread and picks the boxes up on a later frame, so that frames pass on time
//! while a detection runs.

use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use crate::engine::detect::{DETECTOR_MAX_SIDE, FaceBox, FaceDetector, Reduction};
use crate::engine::image::ImageView;

#[derive(Default)]
struct Slot {
    /// A luma image waiting for the worker: data, width, height, and its frame's time.
    request: Option<(Vec<u8>, usize, usize, f64)>,
    /// How the queued image maps back to the frame.
    reduction: Reduction,
    /// Bumped by a discontinuity: a detection started before it is dropped.
    generation: u64,
    /// The last detection's boxes and the time of its frame.
    result: Option<(Vec<FaceBox>, f64)>,
    /// Buffers handed back for reuse.
    spare: Vec<u8>,
    busy: bool,
    quit: bool,
    /// What the last detection that panicked said, until the element takes it.
    failure: Option<String>,
}

struct Shared {
    slot: Mutex<Slot>,
    wake: Condvar,
}

/// The detection thread of one element instance.
pub struct DetectionWorker {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl DetectionWorker {
    pub fn new() -> std::io::Result<DetectionWorker> {
        DetectionWorker::with_detector(|| {
            let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
            move |view: &ImageView| detector.detect(view)
        })
    }

    /// A worker whose detections are made by a detector from `make` (made again after
    /// one panics).
    pub fn with_detector<D>(
        make: impl Fn() -> D + Send + 'static,
    ) -> std::io::Result<DetectionWorker>
    where
        D: FnMut(&ImageView) -> Vec<FaceBox>,
    {
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot::default()),
            wake: Condvar::new(),
        });
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("facecompose-detect".into())
            .spawn(move || run(&s, make))?;
        Ok(DetectionWorker {
            shared,
            thread: Some(thread),
        })
    }

    /// Why the last failed detection failed, once: a detector that panicked (the frame
    /// found no face and the next detection runs on a new detector).
    pub fn take_failure(&self) -> Option<String> {
        let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        slot.failure.take()
    }

    /// Whether a detection is queued or running.
    pub fn busy(&self) -> bool {
        let slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        slot.busy || slot.request.is_some()
    }

    /// Queues a detection on a copy of `luma` (channel 0 of the view), or of its `crop`
    /// (`x0, y0, x1, y1`), reduced as [`Reduction::reduce`] does, unless a detection is
    /// queued or running; returns whether it was queued.
    pub fn request(
        &self,
        luma: &ImageView,
        crop: Option<(usize, usize, usize, usize)>,
        time: f64,
    ) -> bool {
        let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        if slot.busy || slot.request.is_some() {
            return false;
        }
        let mut data = std::mem::take(&mut slot.spare);
        let Some(reduction) = Reduction::reduce(luma, crop, &mut data) else {
            slot.spare = data;
            return false;
        };
        slot.reduction = reduction;
        slot.request = Some((data, reduction.width, reduction.height, time));
        self.shared.wake.notify_one();
        true
    }

    /// Waits until a queued or running detection has finished (for pipelines that are
    /// not live, where a frame may wait so that a transcode changes every frame a live
    /// run would).
    pub fn wait(&self) {
        let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        while (slot.busy || slot.request.is_some()) && !slot.quit {
            slot = self
                .shared
                .wake
                .wait(slot)
                .unwrap_or_else(|e| e.into_inner());
        }
    }

    /// The boxes of the last finished detection and its frame's time, once.
    pub fn take_result(&self) -> Option<(Vec<FaceBox>, f64)> {
        let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        slot.result.take()
    }

    /// Drops a queued request and any result (a discontinuity).
    pub fn clear(&self) {
        let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((data, ..)) = slot.request.take() {
            slot.spare = data;
        }
        slot.result = None;
        slot.generation += 1;
    }
}

fn run<D>(shared: &Shared, make: impl Fn() -> D)
where
    D: FnMut(&ImageView) -> Vec<FaceBox>,
{
    let mut detector = make();
    loop {
        let (data, w, h, time, generation, reduction) = {
            let mut slot = shared.slot.lock().unwrap_or_else(|e| e.into_inner());
            loop {
                if slot.quit {
                    return;
                }
                if let Some((d, w, h, t)) = slot.request.take() {
                    slot.busy = true;
                    break (d, w, h, t, slot.generation, slot.reduction);
                }
                slot = shared.wake.wait(slot).unwrap_or_else(|e| e.into_inner());
            }
        };
        // A detector that panics fails this detection, not the thread: `busy` is cleared
        // below whatever happened, so that the element goes on asking.
        let found =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                match ImageView::new(&data, w, h, w, 1) {
                    Ok(view) => detector(&view),
                    Err(_) => Vec::new(),
                }
            }));
        let (mut faces, failure) = match found {
            Ok(faces) => (faces, None),
            Err(panic) => {
                detector = make();
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "no message".into());
                (Vec::new(), Some(what))
            }
        };
        reduction.to_frame(&mut faces);
        let mut slot = shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        slot.busy = false;
        slot.spare = data;
        if failure.is_some() {
            slot.failure = failure;
        }
        if !slot.quit && slot.generation == generation {
            slot.result = Some((faces, time));
        }
        drop(slot);
        shared.wake.notify_all();
    }
}

impl Drop for DetectionWorker {
    fn drop(&mut self) {
        {
            let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
            slot.quit = true;
        }
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;
    use std::time::Duration;

    use super::*;
    use crate::engine::scheme::Scheme;
    use crate::engine::track::face_region;
    use crate::trainer::manifest::read_sample;

    fn detect(
        worker: &DetectionWorker,
        luma: &ImageView,
        crop: Option<(usize, usize, usize, usize)>,
    ) -> Vec<FaceBox> {
        assert!(worker.request(luma, crop, 0.0));
        loop {
            if let Some((faces, _)) = worker.take_result() {
                return faces;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// A detector that panics fails that detection only: the worker is not left busy, the
    /// element learns why once, and the next detection runs on a new detector.
    #[test]
    fn a_detector_panic_fails_one_detection_not_the_worker() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let calls = Arc::new(AtomicUsize::new(0));
        let c = calls.clone();
        let worker = DetectionWorker::with_detector(move || {
            let c = c.clone();
            move |_: &ImageView| {
                if c.fetch_add(1, Ordering::SeqCst) == 0 {
                    panic!("the detector broke");
                }
                vec![FaceBox {
                    x: 1.0,
                    y: 2.0,
                    width: 30.0,
                    height: 30.0,
                    score: 1.0,
                }]
            }
        })
        .unwrap();
        let pixels = vec![128u8; 64 * 64];
        let luma = ImageView::new(&pixels, 64, 64, 64, 1).unwrap();
        assert!(worker.request(&luma, None, 0.0));
        worker.wait();
        assert!(!worker.busy());
        assert_eq!(worker.take_result().map(|(f, _)| f.len()), Some(0));
        assert_eq!(worker.take_failure().as_deref(), Some("the detector broke"));
        assert_eq!(worker.take_failure(), None);
        assert!(worker.request(&luma, None, 0.1));
        worker.wait();
        assert_eq!(worker.take_result().map(|(f, _)| f.len()), Some(1));
        assert_eq!(calls.load(Ordering::SeqCst), 2);
    }

    /// The drift check's detection on a crop around the face finds the face the whole
    /// frame's detection finds, in frame pixels.
    #[test]
    fn a_crop_around_the_face_finds_the_whole_frames_face() {
        let data = std::env::var_os("FACECOMPOSE_DATA")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
        let Ok(entries) = std::fs::read_dir(data.join("faces68/test")) else {
            eprintln!("SKIPPED: real face data not found at ../shared/data or $FACECOMPOSE_DATA");
            return;
        };
        let mut images: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "jpg" || e == "png"))
            .collect();
        images.sort();
        let worker = DetectionWorker::new().unwrap();
        let (mut compared, mut agreed) = (0, 0);
        let (mut whole_s, mut crop_s) = (Vec::new(), Vec::new());
        for path in images.iter().step_by(12) {
            let sample = read_sample(&Scheme::ibug68(), path, None, None).unwrap();
            let grey = sample.image.to_gray();
            let luma = grey.view();
            let truth = FaceBox::of_points(&sample.shape);
            let t = std::time::Instant::now();
            let whole = detect(&worker, &luma, None);
            whole_s.push(t.elapsed().as_secs_f64());
            let Some(face) = truth.best_overlap(&whole, 0.3) else {
                continue;
            };
            compared += 1;
            let crop = face_region(&sample.shape, luma.width(), luma.height());
            let t = std::time::Instant::now();
            let cropped = detect(&worker, &luma, Some(crop));
            crop_s.push(t.elapsed().as_secs_f64());
            if face.best_overlap(&cropped, 0.5).is_some() {
                agreed += 1;
            }
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0) * 1e3
        };
        eprintln!(
            "{agreed} of {compared} faces found again in their crop; median detection {:.1} ms \
             on the whole frame, {:.1} ms on the crop",
            median(&mut whole_s),
            median(&mut crop_s)
        );
        assert!(compared >= 30, "{compared} faces compared");
        assert!(agreed * 10 >= compared * 9, "{agreed} of {compared}");
    }
}
