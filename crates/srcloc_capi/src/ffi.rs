//! What every entry point shares: the panic guard and the per-thread last error, pointer
//! and length checks, and the opaque-handle lifecycle.

use std::cell::RefCell;
use std::ffi::{CStr, CString, c_char};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use kmeans_tree::KmeansError;
use ransac_core::RansacError;

use crate::{
    SRCLOC_ERR_BAD_FILE, SRCLOC_ERR_INVALID_INPUT, SRCLOC_ERR_IO, SRCLOC_ERR_NULL_POINTER,
    SRCLOC_ERR_PANIC, SRCLOC_OK, SrclocStatus,
};

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

pub(crate) struct Failure {
    pub(crate) status: SrclocStatus,
    pub(crate) message: String,
}

impl Failure {
    pub(crate) fn new(status: SrclocStatus, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
        }
    }
    pub(crate) fn invalid(arg: &str, reason: impl std::fmt::Display) -> Self {
        Self::new(SRCLOC_ERR_INVALID_INPUT, format!("{arg}: {reason}"))
    }
}

impl From<RansacError> for Failure {
    fn from(e: RansacError) -> Self {
        Self::new(SRCLOC_ERR_INVALID_INPUT, e.to_string())
    }
}

impl From<KmeansError> for Failure {
    fn from(e: KmeansError) -> Self {
        let status = match e {
            KmeansError::InvalidInput { .. } => SRCLOC_ERR_INVALID_INPUT,
            KmeansError::BadFile { .. } => SRCLOC_ERR_BAD_FILE,
            KmeansError::Io { .. } => SRCLOC_ERR_IO,
        };
        Self::new(status, e.to_string())
    }
}

fn set_last_error(message: &str) {
    // Interior NULs cannot occur in our messages, but a path could carry one.
    let c = CString::new(message.replace('\0', "\\0")).unwrap_or_default();
    LAST_ERROR.with(|cell| *cell.borrow_mut() = c);
}

/// Runs one entry point: catches panics, records the message, returns the status.
pub(crate) fn guard(f: impl FnOnce() -> Result<(), Failure>) -> SrclocStatus {
    let failure = match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => None,
        Ok(Err(failure)) => Some(failure),
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Some(Failure::new(
                SRCLOC_ERR_PANIC,
                format!("internal error: {what}"),
            ))
        }
    };
    match failure {
        None => {
            set_last_error("");
            SRCLOC_OK
        }
        Some(f) => {
            set_last_error(&f.message);
            f.status
        }
    }
}

pub(crate) fn non_null<T>(ptr: *const T, arg: &str) -> Result<(), Failure> {
    if ptr.is_null() {
        return Err(Failure::new(
            SRCLOC_ERR_NULL_POINTER,
            format!("{arg}: is a null pointer"),
        ));
    }
    if !ptr.is_aligned() {
        return Err(Failure::invalid(arg, "is not aligned for its element type"));
    }
    Ok(())
}

/// `len` elements at `ptr`, which must be non-null.
///
/// # Safety
/// `ptr` must point to `len` readable elements (the caller's contract).
pub(crate) unsafe fn input<'a, T>(
    ptr: *const T,
    len: usize,
    arg: &str,
) -> Result<&'a [T], Failure> {
    non_null(ptr, arg)?;
    // SAFETY: non-null and aligned (checked), `len` elements by the caller's contract.
    Ok(unsafe { std::slice::from_raw_parts(ptr, len) })
}

/// `len` writable elements at `ptr`, which must be non-null.
///
/// # Safety
/// `ptr` must point to `len` writable elements not aliased by any input.
pub(crate) unsafe fn output<'a, T>(
    ptr: *mut T,
    len: usize,
    arg: &str,
) -> Result<&'a mut [T], Failure> {
    non_null(ptr.cast_const(), arg)?;
    // SAFETY: as in `input`, and the caller hands us exclusive access.
    Ok(unsafe { std::slice::from_raw_parts_mut(ptr, len) })
}

/// The output array at `ptr` (`arg`, non-null), whose length `len` (the argument
/// `<arg>_len`) must be exactly `want` (`what` says why): every array getter's two checks.
///
/// # Safety
/// As [`output`].
pub(crate) unsafe fn output_exact<'a, T>(
    ptr: *mut T,
    len: usize,
    arg: &str,
    want: usize,
    what: &str,
) -> Result<&'a mut [T], Failure> {
    // SAFETY: the caller's contract.
    let out = unsafe { output(ptr, len, arg) }?;
    check_len(&format!("{arg}_len"), len, want, what)?;
    Ok(out)
}

/// Reinterprets a flat buffer of `W * rows` values as `rows` arrays of `W`.
pub(crate) fn rows_of<const W: usize>(
    flat: &[f64],
    arg: &str,
    what: &str,
) -> Result<Vec<[f64; W]>, Failure> {
    if flat.len() % W != 0 {
        return Err(Failure::invalid(
            arg,
            format!("{} values is not a multiple of {W} ({what})", flat.len()),
        ));
    }
    Ok(flat
        .chunks_exact(W)
        .map(|c| std::array::from_fn(|i| c[i]))
        .collect())
}

pub(crate) fn check_len(arg: &str, got: usize, want: usize, what: &str) -> Result<(), Failure> {
    if got != want {
        return Err(Failure::invalid(
            arg,
            format!("has {got} values, expected {want} ({what})"),
        ));
    }
    Ok(())
}

/// The last error message of this thread ("" after a success); see
/// [`crate::srcloc_last_error_message`].
pub(crate) fn last_error_ptr() -> *const c_char {
    // `with` panics once the thread's locals are torn down (a call from a TLS destructor).
    catch_unwind(|| LAST_ERROR.with(|cell| cell.borrow().as_ptr())).unwrap_or(c"".as_ptr())
}

/// Sets `*out` to null so that it is null after any failure; `out` must be non-null.
///
/// # Safety
/// `out` must be null or writable.
unsafe fn clear_out<H>(out: *mut *mut H, arg: &str) -> Result<(), Failure> {
    non_null(out.cast_const(), arg)?;
    // SAFETY: checked non-null; the caller's contract makes it writable.
    unsafe { *out = std::ptr::null_mut() };
    Ok(())
}

/// Stores `handle` boxed in `*out`; ownership passes to C until [`free_handle`].
///
/// # Safety
/// `out` must be non-null (see [`clear_out`]) and writable.
unsafe fn hand_out<H>(out: *mut *mut H, handle: H) {
    // SAFETY: the caller's contract.
    unsafe { *out = Box::into_raw(Box::new(handle)) };
}

/// The body of an entry point that creates a handle: `*out` is set to null first (so that
/// it is null after any failure), then to the boxed handle `make` returns.
///
/// # Safety
/// `out` must be null or writable; `make` runs under the entry point's own contract.
pub(crate) unsafe fn new_handle<H>(
    out: *mut *mut H,
    arg: &str,
    make: impl FnOnce() -> Result<H, Failure>,
) -> SrclocStatus {
    guard(|| {
        // SAFETY: the caller's contract.
        unsafe { clear_out(out, arg) }?;
        let handle = make()?;
        // SAFETY: checked non-null by `clear_out`.
        unsafe { hand_out(out, handle) };
        Ok(())
    })
}

/// The body of an entry point that fills one struct: `*out` (`arg` in the error) is set
/// to what `value` returns. `value` runs first, so the checks it makes come before that of
/// `out`.
///
/// # Safety
/// `out` must be null or point to a writable `T`; `value` runs under the entry point's own
/// contract.
pub(crate) unsafe fn fill<T>(
    out: *mut T,
    arg: &str,
    value: impl FnOnce() -> Result<T, Failure>,
) -> SrclocStatus {
    guard(|| {
        let value = value()?;
        // SAFETY: the caller's contract.
        unsafe { output(out, 1, arg) }?[0] = value;
        Ok(())
    })
}

/// The live handle at `ptr`; `arg` names it in the error.
///
/// # Safety
/// `ptr` must be null or a live handle from [`hand_out`].
pub(crate) unsafe fn handle_ref<'a, H>(ptr: *const H, arg: &str) -> Result<&'a H, Failure> {
    non_null(ptr, arg)?;
    // SAFETY: a live handle by the caller's contract.
    Ok(unsafe { &*ptr })
}

/// Frees a handle from [`hand_out`]; null is a no-op.
///
/// # Safety
/// `ptr` must be null or a live handle, not used afterwards.
pub(crate) unsafe fn free_handle<H>(ptr: *mut H) {
    if !ptr.is_null() {
        // SAFETY: a handle from `hand_out`, freed once by the caller's contract.
        let owned = unsafe { Box::from_raw(ptr) };
        // Dropping plain vectors does not panic; the guard keeps the promise regardless.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(owned)));
    }
}

/// The options at `ptr`, or `default` for a null pointer (how C callers ask for the
/// defaults).
///
/// # Safety
/// `ptr` must be null or point to a readable `T`.
pub(crate) unsafe fn options_or<T: Copy>(ptr: *const T, default: T) -> Result<T, Failure> {
    if ptr.is_null() {
        return Ok(default);
    }
    // SAFETY: the caller's contract.
    Ok(unsafe { input(ptr, 1, "options") }?[0])
}

/// A NUL-terminated UTF-8 path.
pub(crate) fn path_arg<'a>(path: *const c_char) -> Result<&'a Path, Failure> {
    non_null(path, "path")?;
    // SAFETY: a NUL-terminated string by the caller's contract.
    let s = unsafe { CStr::from_ptr(path) };
    let s = s
        .to_str()
        .map_err(|_| Failure::invalid("path", "is not UTF-8"))?;
    Ok(Path::new(s))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::srcloc_last_error_message;

    #[test]
    fn a_panic_becomes_a_status_and_a_message() {
        let status = guard(|| panic!("boom {}", 42));
        assert_eq!(status, SRCLOC_ERR_PANIC);
        // SAFETY: never null, NUL-terminated.
        let message = unsafe { CStr::from_ptr(srcloc_last_error_message()) };
        assert_eq!(message.to_str().unwrap(), "internal error: boom 42");
        assert_eq!(guard(|| Ok(())), SRCLOC_OK);
        // SAFETY: as above.
        assert!(unsafe { CStr::from_ptr(srcloc_last_error_message()) }.is_empty());
    }
}
