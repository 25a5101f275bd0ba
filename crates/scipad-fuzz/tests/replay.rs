//! Replays every file of `fuzz/corpus/<target>/` (seeds and whatever libFuzzer found and kept)
//! through its target on stable Rust: no panic, and no single allocation above
//! [`ALLOCATION_CAP`] (an input of a few KB must not make a parser reserve gigabytes because a
//! header says so).

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Larger than any honest input here needs (a 1242×375 RGB frame is 1.4 MB), far below what a
/// lying header asks for.
const ALLOCATION_CAP: usize = 256 << 20;

/// Passes through to the system allocator, refusing (null: Rust aborts naming the size) any
/// request above the cap, and remembering the largest one seen.
struct Capped;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Capped {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        if layout.size() > ALLOCATION_CAP {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        if layout.size() > ALLOCATION_CAP {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        if new_size > ALLOCATION_CAP {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Capped = Capped;

fn corpus_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus")
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .collect();
    v.sort();
    v
}

#[test]
fn every_corpus_file_is_handled_without_a_panic_or_a_huge_allocation() {
    let root = corpus_root();
    let mut total = 0;
    for target in scipad_fuzz::TARGETS {
        let dir = root.join(target.name);
        let inputs = files(&dir);
        assert!(
            !inputs.is_empty(),
            "{}: no corpus for target {} (seed it: scripts/fuzz.sh seeds)",
            dir.display(),
            target.name
        );
        for input in &inputs {
            let data = std::fs::read(input).unwrap();
            // Printed first so that an abort (a refused allocation) still names the input.
            eprintln!("{} {}", target.name, input.display());
            let outcome = std::panic::catch_unwind(|| (target.run)(&data));
            assert!(
                outcome.is_ok(),
                "target {} panicked on {} (replay: cargo +nightly fuzz run {} {})",
                target.name,
                input.display(),
                target.name,
                input.display()
            );
        }
        total += inputs.len();
    }
    eprintln!(
        "{total} inputs, largest single allocation {} bytes",
        LARGEST.load(Ordering::Relaxed)
    );
}

#[test]
fn every_corpus_folder_has_a_target() {
    for dir in files_and_dirs(&corpus_root()) {
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        if name == "config" && !cfg!(feature = "train") {
            continue; // built without scipad-train
        }
        assert!(
            scipad_fuzz::target(&name).is_some(),
            "{}: no fuzz target called {name}",
            dir.display()
        );
    }
}

fn files_and_dirs(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect()
}

/// The allocation cap itself works (otherwise the test above proves nothing).
#[test]
fn the_cap_is_enforced() {
    let before = LARGEST.load(Ordering::Relaxed);
    let v: Vec<u8> = Vec::with_capacity(1 << 20);
    drop(v);
    assert!(LARGEST.load(Ordering::Relaxed) >= (1 << 20).max(before));
    let refused =
        unsafe { ALLOCATOR.alloc(Layout::from_size_align(ALLOCATION_CAP + 1, 8).unwrap()) };
    assert!(refused.is_null());
}
