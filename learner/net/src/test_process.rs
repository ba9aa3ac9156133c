//! Tests that need a process of their own (test-only).
//!
//! libtorch keeps one random generator per process, and the test harness runs tests on threads
//! beside each other, so a test that seeds it and compares what it draws afterwards runs again
//! alone in a child process of the test binary.

/// Runs the test `name` (its full path, e.g. `nn::dropout::tests::x`) alone in a child process
/// with the environment variable `var` set (the test does its work only then); panics unless it
/// passes, and returns what it printed.
pub fn run_alone(name: &str, var: &str) -> String {
    let exe = std::env::current_exe().expect("the test binary's path");
    let out = std::process::Command::new(exe)
        .args(["--exact", name, "--nocapture", "--test-threads=1"])
        .env(var, "1")
        .output()
        .expect("starting the test binary");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{name} failed alone:\n{text}");
    text
}
