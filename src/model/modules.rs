//! The subfolders a model directory's loaders need besides its weight files: the
//! module folders of a sentence-transformers model (`1_Pooling/`, `2_Normalize/`, …),
//! named by the `path` entries of its `modules.json`. A writer that mirrors a model
//! (`init`'s `base/`, `merge`'s output) copies them byte for byte after the weights and
//! the top-level non-weight files, so the output loads like the input.
//!
//! Only folders `modules.json` names are copied (never other subdirectories such as
//! `onnx/`, which hold other weight formats that gse would not update); a name that
//! leaves the directory (absolute, or with `..`) or is not a directory is skipped.

use std::path::{Component, Path, PathBuf};

use crate::error::Result;

/// The module folders named by `dir/modules.json` that exist under `dir`, in file order.
pub fn module_folders(dir: &Path) -> Result<Vec<PathBuf>> {
    let p = dir.join("modules.json");
    if !p.is_file() {
        return Ok(Vec::new());
    }
    let text = crate::io::file::read_text_capped(&p, crate::io::file::JSON_CAP)?;
    let Ok(serde_json::Value::Array(items)) = serde_json::from_str::<serde_json::Value>(&text)
    else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for item in items {
        let Some(rel) = item.get("path").and_then(|v| v.as_str()) else {
            continue;
        };
        let rel = Path::new(rel);
        let inside = !rel.as_os_str().is_empty()
            && rel.components().all(|c| matches!(c, Component::Normal(_)));
        if inside && dir.join(rel).is_dir() && !out.contains(&rel.to_path_buf()) {
            out.push(rel.to_path_buf());
        }
    }
    Ok(out)
}

/// Copies the module folders of the model directory `src` into `dest` (recursively,
/// regular files only, each a new file). Returns the folders copied.
pub fn copy_module_folders(src: &Path, dest: &Path) -> Result<Vec<PathBuf>> {
    let folders = module_folders(src)?;
    for rel in &folders {
        crate::io::writer::copy_tree(&src.join(rel), &dest.join(rel))?;
    }
    Ok(folders)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_snapshot_folder_of_symlinks_is_copied_as_files() {
        // A Hugging Face snapshot: every file a symlink into `blobs/`.
        let d = std::env::temp_dir().join(format!("gse-modules-links-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        let (blobs, snap, dest) = (d.join("blobs"), d.join("snap"), d.join("dest"));
        std::fs::create_dir_all(&blobs).unwrap();
        std::fs::create_dir_all(snap.join("1_Pooling")).unwrap();
        std::fs::create_dir_all(snap.join("2_Dir")).unwrap();
        std::fs::create_dir_all(&dest).unwrap();
        std::fs::write(blobs.join("a"), b"{\"pooling_mode_cls_token\": true}").unwrap();
        std::fs::write(
            blobs.join("m"),
            br#"[{"path":"1_Pooling"},{"path":"2_Dir"}]"#,
        )
        .unwrap();
        std::os::unix::fs::symlink("../../blobs/a", snap.join("1_Pooling/config.json")).unwrap();
        std::os::unix::fs::symlink("../blobs/m", snap.join("modules.json")).unwrap();
        // A link to a directory is not followed.
        std::os::unix::fs::symlink("../../blobs", snap.join("2_Dir/up")).unwrap();
        let copied = copy_module_folders(&snap, &dest).unwrap();
        assert_eq!(copied.len(), 2);
        let out = dest.join("1_Pooling/config.json");
        assert!(!std::fs::symlink_metadata(&out)
            .unwrap()
            .file_type()
            .is_symlink());
        assert_eq!(
            std::fs::read(&out).unwrap(),
            b"{\"pooling_mode_cls_token\": true}"
        );
        assert!(std::fs::symlink_metadata(dest.join("2_Dir/up")).is_err());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn only_named_folders_inside_the_directory_are_copied() {
        let d = std::env::temp_dir().join(format!("gse-modules-{}", std::process::id()));
        let (src, dest) = (d.join("src"), d.join("dest"));
        std::fs::create_dir_all(src.join("1_Pooling/sub")).unwrap();
        std::fs::create_dir_all(src.join("onnx")).unwrap();
        std::fs::create_dir_all(&dest).unwrap();
        std::fs::write(
            src.join("1_Pooling/config.json"),
            b"{\"pooling_mode_mean_tokens\": true}",
        )
        .unwrap();
        std::fs::write(src.join("1_Pooling/sub/x"), b"x").unwrap();
        std::fs::write(src.join("onnx/model.onnx"), b"big").unwrap();
        std::fs::write(
            src.join("modules.json"),
            br#"[{"idx":0,"name":"0","path":"","type":"sentence_transformers.models.Transformer"},
                 {"idx":1,"name":"1","path":"1_Pooling","type":"sentence_transformers.models.Pooling"},
                 {"idx":2,"name":"2","path":"../escape","type":"x"},
                 {"idx":3,"name":"3","path":"2_Normalize","type":"sentence_transformers.models.Normalize"}]"#,
        )
        .unwrap();
        let copied = copy_module_folders(&src, &dest).unwrap();
        assert_eq!(copied, vec![PathBuf::from("1_Pooling")]);
        assert_eq!(
            std::fs::read(dest.join("1_Pooling/config.json")).unwrap(),
            std::fs::read(src.join("1_Pooling/config.json")).unwrap()
        );
        assert_eq!(std::fs::read(dest.join("1_Pooling/sub/x")).unwrap(), b"x");
        assert!(!dest.join("onnx").exists());
        std::fs::remove_dir_all(&d).unwrap();
    }
}
