//! Embeds the commit the binary is built from (`DEXDEFORM_BUILD_COMMIT`): results name the code
//! that made them, not whatever the checkout holds when they are run.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let o = Command::new("git").args(args).output().ok().filter(|o| o.status.success())?;
    Some(String::from_utf8_lossy(&o.stdout).trim().to_string())
}

fn main() {
    let commit = match git(&["rev-parse", "HEAD"]) {
        Some(h) if !h.is_empty() => {
            let dirty =
                git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{h}-dirty")
            } else {
                h
            }
        }
        _ => "unknown".to_string(),
    };
    println!("cargo:rustc-env=DEXDEFORM_BUILD_COMMIT={commit}");
    // Rebuilt when HEAD moves or the branch it points to gets a commit, and when sources change
    // (cargo's own rule for the package; the dirty flag follows the sources).
    let mut watch = vec!["HEAD".to_string(), "packed-refs".to_string()];
    watch.extend(git(&["symbolic-ref", "-q", "HEAD"]));
    for name in watch {
        // Only files that exist: a missing one (often `packed-refs`) would rebuild every time.
        if let Some(p) = git(&["rev-parse", "--git-path", &name]).filter(|p| std::path::Path::new(p).exists())
        {
            println!("cargo:rerun-if-changed={p}");
        }
    }
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=../core/src");
}
