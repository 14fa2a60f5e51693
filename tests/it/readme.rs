//! The README's set-up promise: exactly two commands under "Set up on a fresh machine"
//! (the demo and the tests, nothing installed by hand), and `.ci/run` runs the second
//! word for word.

use std::path::Path;

fn read(rel: &str) -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)).unwrap()
}

/// The lines of the first ```sh block after `heading`, comments stripped.
fn setup_commands(readme: &str, heading: &str) -> Vec<String> {
    let after = &readme[readme
        .find(heading)
        .expect("the README has its set-up section")..];
    let block = after.split("```sh\n").nth(1).expect("a sh block");
    let block = &block[..block.find("```").expect("the block ends")];
    block
        .lines()
        .map(|l| l.split(" #").next().unwrap_or("").trim().to_string())
        .filter(|l| !l.is_empty())
        .collect()
}

#[test]
fn the_readme_sets_up_with_two_commands_and_ci_runs_the_second() {
    let readme = read("README.md");
    let cmds = setup_commands(&readme, "## Set up on a fresh machine");
    assert_eq!(
        cmds,
        ["bash scripts/demo.sh", "cargo test --locked"],
        "the set-up block"
    );
    let section = &readme[readme.find("## Set up on a fresh machine").unwrap()..];
    let section = &section[..section[3..].find("\n## ").map_or(section.len(), |i| i + 3)];
    assert!(
        !section.contains("pip install numpy"),
        "the set-up section asks for a manual install"
    );
    let ci = read(".ci/run");
    let last = ci
        .lines()
        .map(str::trim)
        .rfind(|l| !l.is_empty() && !l.starts_with('#'))
        .unwrap();
    assert_eq!(last, cmds[1], ".ci/run's last command");
    assert!(
        !ci.contains("pip install"),
        ".ci/run installs something by hand"
    );
}
