//! Pretrained weights: where they come from ([`WeightSource`], [`resolve`]) and how they become
//! models ([`load_text_encoder`], [`init_varmap_from_safetensors`], [`init_resnet18`]).
//!
//! Hub files are resolved through the Hugging Face cache layout that `huggingface_hub` and
//! `hf-hub` share (`<cache>/models--org--name/{refs/<revision>, snapshots/<commit>/<file>}`):
//!
//! * cache directory: `$HF_HUB_CACHE`, else `$HF_HOME/hub`, else `~/.cache/huggingface/hub`;
//! * the cache is looked at first; a file found there is used without any network access;
//! * `HF_HUB_OFFLINE=1` (or `true`/`yes`/`on`): cache only, a missing file is an error that names
//!   the repository, revision and file and says how to fetch it;
//! * otherwise a missing file is downloaded with hf-hub's blocking (ureq) API into that cache
//!   (`HF_ENDPOINT` and `HF_TOKEN` are honoured, as is the token file `$HF_HOME/token`).
//!
//! Two ways to turn safetensors into a model, because the two encoders are used differently:
//!
//! * the SigLIP text tower is frozen: [`load_text_encoder`] memory-maps the checkpoint into a
//!   plain (non-trainable) `VarBuilder`, nothing lands in the caller's `VarMap`;
//! * the ResNet is fine-tuned: the caller builds [`ResNet18Trunk`] from its own `VarMap`-backed
//!   `VarBuilder` (e.g. under `"backbone"`), then [`init_resnet18`] /
//!   [`init_varmap_from_safetensors`] overwrite those `Var`s by name with the pretrained values,
//!   so they stay trainable and are saved with the rest of the model. Batch-norm running
//!   statistics are loaded the same way (they are `Var`s of the `VarMap` too).
use std::collections::HashSet;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};

#[cfg(test)]
use crate::model::resnet::ResNet18Trunk;
use crate::model::siglip_text::{SiglipTextConfig, SiglipTextModel, TextEncoder, TextError};

/// `google/siglip-base-patch16-224`: the paper's text encoder.
pub const SIGLIP_BASE_REPO: &str = "google/siglip-base-patch16-224";
/// `timm/resnet18.tv_in1k`: torchvision's ImageNet ResNet-18 weights in safetensors.
pub const RESNET18_REPO: &str = "timm/resnet18.tv_in1k";
/// Files [`load_text_encoder`] reads.
pub const TEXT_ENCODER_FILES: [&str; 3] = ["model.safetensors", "config.json", "tokenizer.json"];
/// Files [`init_resnet18`] reads.
pub const RESNET_FILES: [&str; 1] = ["model.safetensors"];

/// Where pretrained files come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightSource {
    /// A Hugging Face Hub model repository at a revision (branch, tag or commit hash).
    Hub { repo: String, revision: String },
    /// A local directory holding the files under their hub names.
    Dir(PathBuf),
}

impl WeightSource {
    pub fn hub(repo: impl Into<String>, revision: impl Into<String>) -> Self {
        Self::Hub {
            repo: repo.into(),
            revision: revision.into(),
        }
    }

    /// `google/siglip-base-patch16-224` at `main`.
    pub fn siglip_base() -> Self {
        Self::hub(SIGLIP_BASE_REPO, "main")
    }

    /// `timm/resnet18.tv_in1k` at `main`.
    pub fn resnet18_imagenet() -> Self {
        Self::hub(RESNET18_REPO, "main")
    }
}

impl std::fmt::Display for WeightSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Hub { repo, revision } => write!(f, "hub:{repo}@{revision}"),
            Self::Dir(d) => write!(f, "dir:{}", d.display()),
        }
    }
}

/// Failure to locate a file.
#[derive(Debug, thiserror::Error)]
pub enum HubError {
    #[error("weights directory {0} does not exist or is not a directory")]
    NotADirectory(PathBuf),
    #[error("`{file}` is missing from the weights directory {dir}")]
    MissingLocalFile { dir: PathBuf, file: String },
    #[error(
        "`{file}` of {repo} (revision {revision}) is not in the Hugging Face cache {cache} and \
         HF_HUB_OFFLINE is set. Fetch it on a machine with network access, e.g. \
         `huggingface-cli download {repo} {file} --revision {revision}` (with HF_HOME pointing at \
         the same cache), or unset HF_HUB_OFFLINE to let fram download it, or put the files in a \
         directory and use it as the weight source"
    )]
    OfflineMissing {
        repo: String,
        revision: String,
        file: String,
        cache: PathBuf,
    },
    #[error("no Hugging Face cache directory: set HF_HOME (or HF_HUB_CACHE); HOME is not set")]
    NoCacheDir,
    #[error("downloading `{file}` of {repo} (revision {revision}) failed: {source} (set HF_HUB_OFFLINE=1 to use only the cache at {cache})")]
    Download {
        repo: String,
        revision: String,
        file: String,
        cache: PathBuf,
        #[source]
        source: hf_hub::api::sync::ApiError,
    },
}

/// Failure to build a model from pretrained files.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(transparent)]
    Hub(#[from] HubError),
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Text {
        path: PathBuf,
        #[source]
        source: TextError,
    },
    #[error("loading tokenizer {path}: {message}")]
    Tokenizer { path: PathBuf, message: String },
    #[error("{path}: tensor `{name}` has shape {found:?}, the model expects {expected:?}")]
    ShapeMismatch {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("{path} lacks {} tensors the model needs (prefix `{prefix}`), e.g. {}", .missing.len(), .missing.iter().take(5).cloned().collect::<Vec<_>>().join(", "))]
    MissingTensors {
        path: PathBuf,
        prefix: String,
        missing: Vec<String>,
    },
    #[error("{path}: {source}")]
    Candle {
        path: PathBuf,
        #[source]
        source: candle_core::Error,
    },
}

/// Cache location and mode, normally from the environment.
#[derive(Debug, Clone)]
struct HubSettings {
    cache: PathBuf,
    offline: bool,
    endpoint: Option<String>,
    token: Option<String>,
}

fn env_true(v: &str) -> bool {
    matches!(
        v.trim().to_ascii_lowercase().as_str(),
        "1" | "true" | "yes" | "on"
    )
}

impl HubSettings {
    fn from_env() -> Result<Self, HubError> {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let cache = if let Some(c) = var("HF_HUB_CACHE") {
            PathBuf::from(c)
        } else if let Some(h) = var("HF_HOME") {
            PathBuf::from(h).join("hub")
        } else if let Some(home) = var("HOME") {
            PathBuf::from(home)
                .join(".cache")
                .join("huggingface")
                .join("hub")
        } else {
            return Err(HubError::NoCacheDir);
        };
        Ok(Self {
            cache,
            offline: var("HF_HUB_OFFLINE").is_some_and(|v| env_true(&v)),
            endpoint: var("HF_ENDPOINT"),
            token: var("HF_TOKEN"),
        })
    }
}

/// The snapshot directory of `repo@revision` in the cache, if the cache knows the revision.
fn cached_snapshot(cache: &Path, repo: &str, revision: &str) -> Option<PathBuf> {
    let root = cache.join(format!("models--{}", repo.replace('/', "--")));
    let commit = match std::fs::read_to_string(root.join("refs").join(revision)) {
        Ok(c) => c.trim().to_string(),
        // A commit hash has no ref file: the snapshot is named after it.
        Err(_) => revision.to_string(),
    };
    if commit.is_empty() {
        return None;
    }
    let snap = root.join("snapshots").join(commit);
    snap.is_dir().then_some(snap)
}

fn resolve_hub(
    settings: &HubSettings,
    repo: &str,
    revision: &str,
    files: &[&str],
) -> Result<Vec<PathBuf>, HubError> {
    let snapshot = cached_snapshot(&settings.cache, repo, revision);
    let mut api: Option<hf_hub::api::sync::ApiRepo> = None;
    let mut out = Vec::with_capacity(files.len());
    for &file in files {
        if let Some(p) = snapshot
            .as_ref()
            .map(|s| s.join(file))
            .filter(|p| p.is_file())
        {
            out.push(p);
            continue;
        }
        if settings.offline {
            return Err(HubError::OfflineMissing {
                repo: repo.into(),
                revision: revision.into(),
                file: file.into(),
                cache: settings.cache.clone(),
            });
        }
        let download_err = |source| HubError::Download {
            repo: repo.into(),
            revision: revision.into(),
            file: file.into(),
            cache: settings.cache.clone(),
            source,
        };
        if api.is_none() {
            let cache = hf_hub::Cache::new(settings.cache.clone());
            let mut builder = hf_hub::api::sync::ApiBuilder::from_cache(cache).with_progress(true);
            if let Some(e) = &settings.endpoint {
                builder = builder.with_endpoint(e.clone());
            }
            if settings.token.is_some() {
                builder = builder.with_token(settings.token.clone());
            }
            let built = builder.build().map_err(download_err)?;
            api = Some(built.repo(hf_hub::Repo::with_revision(
                repo.into(),
                hf_hub::RepoType::Model,
                revision.into(),
            )));
        }
        if let Some(a) = &api {
            out.push(a.get(file).map_err(download_err)?);
        }
    }
    Ok(out)
}

fn resolve_with(
    source: &WeightSource,
    files: &[&str],
    settings: impl FnOnce() -> Result<HubSettings, HubError>,
) -> Result<Vec<PathBuf>, HubError> {
    match source {
        WeightSource::Dir(dir) => {
            if !dir.is_dir() {
                return Err(HubError::NotADirectory(dir.clone()));
            }
            files
                .iter()
                .map(|f| {
                    let p = dir.join(f);
                    if p.is_file() {
                        Ok(p)
                    } else {
                        Err(HubError::MissingLocalFile {
                            dir: dir.clone(),
                            file: (*f).into(),
                        })
                    }
                })
                .collect()
        }
        WeightSource::Hub { repo, revision } => resolve_hub(&settings()?, repo, revision, files),
    }
}

/// Local paths of `files` from `source`, in order. `Dir`: each must exist there. `Hub`: cache
/// first, then download unless `HF_HUB_OFFLINE` is set (see the module docs).
pub fn resolve(source: &WeightSource, files: &[&str]) -> Result<Vec<PathBuf>, HubError> {
    resolve_with(source, files, HubSettings::from_env)
}

/// What [`init_varmap_from_safetensors`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// Variables set from the file.
    pub loaded: usize,
    /// Full `VarMap` names under the prefix with no tensor in the file (left as they were).
    pub missing: Vec<String>,
    /// File tensors no variable asked for (e.g. ResNet `layer4.*`, `fc.*`), sorted.
    pub unexpected: Vec<String>,
}

fn candle_err(path: &Path) -> impl Fn(candle_core::Error) -> LoadError + '_ {
    move |source| LoadError::Candle {
        path: path.to_path_buf(),
        source,
    }
}

/// Sets every variable of `varmap` whose name is `prefix.<key>` (or `<key>` for an empty prefix)
/// to the file's tensor `<key>`, converted to the variable's dtype and device. Shapes must match.
/// Variables outside the prefix are untouched; the report lists the ones under the prefix that
/// the file lacks and the file tensors nothing used.
pub fn init_varmap_from_safetensors(
    varmap: &VarMap,
    path: &Path,
    prefix: &str,
) -> Result<LoadReport, LoadError> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu).map_err(candle_err(path))?;
    let data = varmap.data().lock().map_err(|_| LoadError::Candle {
        path: path.to_path_buf(),
        source: candle_core::Error::Msg("VarMap lock poisoned".into()),
    })?;
    let mut used: HashSet<&str> = HashSet::new();
    let mut report = LoadReport::default();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let key = if prefix.is_empty() {
            name.as_str()
        } else {
            match name
                .strip_prefix(prefix)
                .and_then(|rest| rest.strip_prefix('.'))
            {
                Some(k) => k,
                None => continue,
            }
        };
        let var = &data[name];
        let Some(t) = tensors.get(key) else {
            report.missing.push(name.clone());
            continue;
        };
        if t.dims() != var.dims() {
            return Err(LoadError::ShapeMismatch {
                path: path.to_path_buf(),
                name: key.into(),
                expected: var.dims().to_vec(),
                found: t.dims().to_vec(),
            });
        }
        let value = t
            .to_dtype(var.dtype())
            .and_then(|t| t.to_device(var.device()))
            .map_err(candle_err(path))?;
        var.set(&value).map_err(candle_err(path))?;
        used.insert(key);
        report.loaded += 1;
    }
    let mut unexpected: Vec<String> = tensors
        .keys()
        .filter(|k| !used.contains(k.as_str()))
        .cloned()
        .collect();
    unexpected.sort();
    report.unexpected = unexpected;
    Ok(report)
}

/// Loads ImageNet ResNet-18 weights (`model.safetensors` of `source`, torchvision names) into the
/// trunk variables that the caller created in `varmap` under `prefix` (with
/// `ResNet18Trunk::new(vb.pp(prefix))`). Every trunk variable, running statistics included, must
/// be in the file; the file's `layer4.*`, `fc.*`, `num_batches_tracked` are ignored.
pub fn init_resnet18(
    varmap: &VarMap,
    prefix: &str,
    source: &WeightSource,
) -> Result<LoadReport, LoadError> {
    let paths = resolve(source, &RESNET_FILES)?;
    init_resnet18_from_file(varmap, prefix, &paths[0])
}

fn init_resnet18_from_file(
    varmap: &VarMap,
    prefix: &str,
    path: &Path,
) -> Result<LoadReport, LoadError> {
    let report = init_varmap_from_safetensors(varmap, path, prefix)?;
    if !report.missing.is_empty() {
        return Err(LoadError::MissingTensors {
            path: path.to_path_buf(),
            prefix: prefix.into(),
            missing: report.missing,
        });
    }
    Ok(report)
}

/// A standalone trunk with pretrained weights as trainable f32 variables of a new `VarMap`
/// (names without prefix), on `device`.
#[cfg(test)]
pub fn load_resnet18(
    source: &WeightSource,
    device: &Device,
) -> Result<(ResNet18Trunk, VarMap), LoadError> {
    let paths = resolve(source, &RESNET_FILES)?;
    let path = &paths[0];
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let trunk = ResNet18Trunk::new(vb).map_err(candle_err(path))?;
    init_resnet18_from_file(&varmap, "", path)?;
    Ok((trunk, varmap))
}

/// The frozen SigLIP text encoder from `source` (`model.safetensors`, `config.json`,
/// `tokenizer.json`), f32 on `device`. The weights are memory-mapped; only `text_model.*` is read.
pub fn load_text_encoder(source: &WeightSource, device: &Device) -> Result<TextEncoder, LoadError> {
    let paths = resolve(source, &TEXT_ENCODER_FILES)?;
    let (weights, config, tokenizer) = (&paths[0], &paths[1], &paths[2]);
    let json = std::fs::read_to_string(config).map_err(|source| LoadError::Io {
        path: config.clone(),
        source,
    })?;
    let cfg = SiglipTextConfig::from_hf_config_json(&json).map_err(|source| LoadError::Text {
        path: config.clone(),
        source,
    })?;
    let tok = tokenizers::Tokenizer::from_file(tokenizer).map_err(|e| LoadError::Tokenizer {
        path: tokenizer.clone(),
        message: e.to_string(),
    })?;
    // SAFETY: the file is memory-mapped read-only; it is a hub-cache or user-provided file that
    // nothing rewrites while the program runs (hub downloads go to a temporary file and are
    // renamed into place).
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[weights], DType::F32, device) }
        .map_err(candle_err(weights))?;
    let model = SiglipTextModel::new(&cfg, vb).map_err(candle_err(weights))?;
    TextEncoder::new(model, tok).map_err(|source| LoadError::Text {
        path: tokenizer.clone(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::siglip_text::tests::{tiny, tiny_model};
    use crate::testutil::max_abs;
    use candle_core::Tensor;
    use std::collections::HashMap;

    const COMMIT: &str = "0123456789abcdef0123456789abcdef01234567";
    const TEXT_REPO: &str = "org/tiny-siglip";
    const RESNET_REPO: &str = "org/tiny-resnet";
    const ENV_CHILD: &str = "FRAM_HUB_TEST_CHILD";

    /// A WordLevel tokenizer with a Whitespace pre-tokenizer, `</s>` = 1 (as SigLIP), unk = 2.
    fn tokenizer_json() -> String {
        let words = [
            "<pad>", "</s>", "<unk>", "pick", "up", "the", "black", "bowl", "and", "place", "it",
            "on", "plate", "a", "open", "drawer",
        ];
        let vocab: serde_json::Map<String, serde_json::Value> = words
            .iter()
            .enumerate()
            .map(|(i, w)| (w.to_string(), serde_json::json!(i)))
            .collect();
        serde_json::json!({
            "version": "1.0",
            "truncation": {"direction": "Right", "max_length": 5, "strategy": "LongestFirst", "stride": 0},
            "padding": null,
            "added_tokens": [
                {"id": 1, "content": "</s>", "single_word": false, "lstrip": false, "rstrip": false,
                 "normalized": false, "special": true},
                {"id": 2, "content": "<unk>", "single_word": false, "lstrip": false, "rstrip": false,
                 "normalized": false, "special": true}
            ],
            "normalizer": null,
            "pre_tokenizer": {"type": "Whitespace"},
            "post_processor": null,
            "decoder": null,
            "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "<unk>"}
        })
        .to_string()
    }

    fn config_json() -> String {
        let c = tiny();
        serde_json::json!({
            "model_type": "siglip",
            "text_config": {
                "vocab_size": c.vocab_size, "hidden_size": c.hidden_size,
                "intermediate_size": c.intermediate_size, "num_hidden_layers": c.num_hidden_layers,
                "num_attention_heads": c.num_attention_heads, "model_type": "siglip_text_model"
            },
            "vision_config": {"hidden_size": 16}
        })
        .to_string()
    }

    /// Writes a hub-layout cache (`<root>/hub/models--org--*`) with a tiny SigLIP (+ a vision
    /// tensor and logit_scale, as the real file) and a ResNet trunk file with extra
    /// `layer4`/`fc`/`num_batches_tracked` entries. Returns the reference models.
    fn write_cache(root: &Path) -> (SiglipTextModel, ResNet18Trunk) {
        let hub = root.join("hub");
        let snap = |repo: &str| -> PathBuf {
            let r = hub.join(format!("models--{}", repo.replace('/', "--")));
            std::fs::create_dir_all(r.join("refs")).unwrap();
            std::fs::write(r.join("refs").join("main"), format!("{COMMIT}\n")).unwrap();
            let s = r.join("snapshots").join(COMMIT);
            std::fs::create_dir_all(&s).unwrap();
            s
        };
        let text = snap(TEXT_REPO);
        let (model, vm) = tiny_model(DType::F32);
        let mut tensors: HashMap<String, Tensor> = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().copy().unwrap()))
            .collect();
        tensors.insert(
            "vision_model.embeddings.patch_embedding.weight".into(),
            Tensor::zeros((4, 3, 2, 2), DType::F32, &Device::Cpu).unwrap(),
        );
        tensors.insert(
            "logit_scale".into(),
            Tensor::zeros(1, DType::F32, &Device::Cpu).unwrap(),
        );
        candle_core::safetensors::save(&tensors, text.join("model.safetensors")).unwrap();
        std::fs::write(text.join("config.json"), config_json()).unwrap();
        std::fs::write(text.join("tokenizer.json"), tokenizer_json()).unwrap();

        let res = snap(RESNET_REPO);
        let rvm = VarMap::new();
        let trunk =
            ResNet18Trunk::new(VarBuilder::from_varmap(&rvm, DType::F32, &Device::Cpu)).unwrap();
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        for (k, v) in rvm.data().lock().unwrap().iter() {
            // Non-trivial running statistics so that eval-mode outputs test them.
            let t = if k.ends_with("running_var") {
                (Tensor::rand(0.5f32, 1.5, v.dims(), &Device::Cpu).unwrap())
                    .copy()
                    .unwrap()
            } else if k.ends_with("running_mean") {
                Tensor::randn(0f32, 0.1, v.dims(), &Device::Cpu).unwrap()
            } else {
                v.as_tensor().copy().unwrap()
            };
            v.set(&t).unwrap();
            tensors.insert(k.clone(), t);
        }
        tensors.insert(
            "layer4.0.conv1.weight".into(),
            Tensor::zeros((2, 2, 3, 3), DType::F32, &Device::Cpu).unwrap(),
        );
        tensors.insert(
            "fc.weight".into(),
            Tensor::zeros((10, 2), DType::F32, &Device::Cpu).unwrap(),
        );
        tensors.insert(
            "bn1.num_batches_tracked".into(),
            Tensor::zeros((), DType::I64, &Device::Cpu).unwrap(),
        );
        candle_core::safetensors::save(&tensors, res.join("model.safetensors")).unwrap();
        (model, trunk)
    }

    fn offline(root: &Path) -> impl FnOnce() -> Result<HubSettings, HubError> {
        let cache = root.join("hub");
        move || {
            Ok(HubSettings {
                cache,
                offline: true,
                endpoint: None,
                token: None,
            })
        }
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        max_abs(&(a - b).unwrap())
    }

    #[test]
    fn resolve_from_cache_dir_and_errors() {
        let tmp = tempfile::tempdir().unwrap();
        write_cache(tmp.path());
        let src = WeightSource::hub(TEXT_REPO, "main");
        let paths = resolve_with(&src, &TEXT_ENCODER_FILES, offline(tmp.path())).unwrap();
        for (p, f) in paths.iter().zip(TEXT_ENCODER_FILES) {
            assert!(p.is_file());
            assert!(
                p.ends_with(Path::new("snapshots").join(COMMIT).join(f)),
                "{p:?}"
            );
        }
        // A commit hash as revision needs no ref file.
        let by_commit = WeightSource::hub(TEXT_REPO, COMMIT);
        assert!(resolve_with(&by_commit, &["config.json"], offline(tmp.path())).is_ok());
        // Offline + missing file: the error names repo, revision, file and how to fetch it.
        let err =
            resolve_with(&src, &["config.json", "spiece.model"], offline(tmp.path())).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, HubError::OfflineMissing { .. }), "{msg}");
        for part in [
            TEXT_REPO,
            "main",
            "spiece.model",
            "HF_HUB_OFFLINE",
            "huggingface-cli download",
        ] {
            assert!(msg.contains(part), "{part} not in: {msg}");
        }
        // Offline + unknown repo.
        let other = WeightSource::hub("org/absent", "v1");
        let msg = resolve_with(&other, &["model.safetensors"], offline(tmp.path()))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("org/absent") && msg.contains("v1"), "{msg}");
        // Online but unreachable endpoint: cached files still resolve without the network, a
        // missing one reports the download failure with repo and file.
        let cache = tmp.path().join("hub");
        let unreachable = || {
            Ok(HubSettings {
                cache,
                offline: false,
                endpoint: Some("http://127.0.0.1:9".into()),
                token: None,
            })
        };
        let err = resolve_with(&src, &["config.json", "absent.bin"], unreachable).unwrap_err();
        assert!(matches!(err, HubError::Download { .. }), "{err}");
        assert!(err.to_string().contains("absent.bin"));
        // Dir source.
        let dir = tmp
            .path()
            .join("hub/models--org--tiny-siglip/snapshots")
            .join(COMMIT);
        let d = WeightSource::Dir(dir.clone());
        assert_eq!(
            resolve_with(&d, &TEXT_ENCODER_FILES, || Err(HubError::NoCacheDir)).unwrap(),
            TEXT_ENCODER_FILES
                .iter()
                .map(|f| dir.join(f))
                .collect::<Vec<_>>()
        );
        let msg = resolve(&d, &["config.json", "nope.json"])
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("nope.json") && msg.contains(&dir.display().to_string()),
            "{msg}"
        );
        assert!(matches!(
            resolve(&WeightSource::Dir(tmp.path().join("no-such-dir")), &["x"]),
            Err(HubError::NotADirectory(_))
        ));
    }

    #[test]
    fn varmap_init_reports_missing_and_unexpected() {
        let tmp = tempfile::tempdir().unwrap();
        let (_, reference) = write_cache(tmp.path());
        let file = tmp
            .path()
            .join("hub/models--org--tiny-resnet/snapshots")
            .join(COMMIT)
            .join("model.safetensors");
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let trunk = ResNet18Trunk::new(vb.pp("backbone")).unwrap();
        // Another module's variable outside the prefix is neither loaded nor "missing".
        let other = vb
            .pp("head")
            .get_with_hints((3, 3), "weight", candle_nn::Init::Const(0.5))
            .unwrap();
        let report = init_varmap_from_safetensors(&vm, &file, "backbone").unwrap();
        assert_eq!(report.loaded, 75);
        assert!(report.missing.is_empty(), "{:?}", report.missing);
        assert_eq!(
            report.unexpected,
            vec![
                "bn1.num_batches_tracked",
                "fc.weight",
                "layer4.0.conv1.weight"
            ]
        );
        assert_eq!(other.to_vec2::<f32>().unwrap()[0][0], 0.5);
        let x = Tensor::randn(0f32, 1., (2, 3, 32, 32), &Device::Cpu).unwrap();
        let a = trunk.forward_t(&x, false).unwrap();
        let b = reference.forward_t(&x, false).unwrap();
        assert!(max_diff(&a, &b) < 1e-5);
        // The loaded values are the VarMap's trainable variables: they get gradients.
        let g = trunk
            .forward_t(&x, true)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let w = vm.data().lock().unwrap()["backbone.conv1.weight"].clone();
        assert!(g.get(&w).is_some());
        // A wrong prefix loads nothing and reports every trunk variable missing.
        let report = init_varmap_from_safetensors(&vm, &file, "nope").unwrap();
        assert_eq!((report.loaded, report.missing.len()), (0, 0));
        let err = init_resnet18_from_file(&vm, "head", &file).unwrap_err();
        assert!(matches!(err, LoadError::MissingTensors { .. }), "{err}");
        // Shape mismatch is an error naming the tensor.
        let bad = VarMap::new();
        VarBuilder::from_varmap(&bad, DType::F32, &Device::Cpu)
            .get_with_hints((1, 1), "conv1.weight", candle_nn::Init::Const(0.))
            .unwrap();
        let err = init_varmap_from_safetensors(&bad, &file, "").unwrap_err();
        assert!(err.to_string().contains("conv1.weight"), "{err}");
    }

    /// The env-driven public path (`HF_HOME`, `HF_HUB_OFFLINE=1`) runs in a child process of this
    /// test binary, so that no test mutates the environment of the parallel test threads.
    #[test]
    fn public_loaders_through_env_offline_cache() {
        if let Ok(root) = std::env::var(ENV_CHILD) {
            child_checks(Path::new(&root));
            return;
        }
        let tmp = tempfile::tempdir().unwrap();
        write_cache(tmp.path());
        let path = module_path!().split_once("::").map(|x| x.1).unwrap_or("");
        let name = format!("{path}::public_loaders_through_env_offline_cache");
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", &name, "--nocapture", "--test-threads=1"])
            .env(ENV_CHILD, tmp.path())
            .env("HF_HOME", tmp.path())
            .env("HF_HUB_OFFLINE", "1")
            .env_remove("HF_HUB_CACHE")
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "child failed:\n{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(stdout.contains("1 passed"), "child ran no test:\n{stdout}");
    }

    fn child_checks(root: &Path) {
        // Rebuild the reference models from the files the parent wrote.
        let snap = |repo: &str| {
            root.join("hub")
                .join(format!("models--{}", repo.replace('/', "--")))
                .join("snapshots")
                .join(COMMIT)
        };
        let text_src = WeightSource::hub(TEXT_REPO, "main");
        let enc = load_text_encoder(&text_src, &Device::Cpu).unwrap();
        assert_eq!(enc.config(), &tiny());
        assert_eq!(enc.pad_id(), 1);
        // HF SigLIP tokenisation: lowercase, punctuation removed, `</s>` appended, padded with
        // `</s>` to 64 (the tokenizer's own truncation to 5 is ignored); unknown words → <unk>.
        let ids = enc
            .tokenize("Pick up the BLACK bowl, and place it on the plate.")
            .unwrap();
        let mut want = vec![3u32, 4, 5, 6, 7, 8, 9, 10, 11, 5, 12, 1];
        want.resize(64, 1);
        assert_eq!(ids, want);
        assert_eq!(
            &enc.tokenize("open the fridge").unwrap()[..4],
            &[14, 5, 2, 1]
        );
        let long = vec!["the"; 100].join(" ");
        let ids = enc.tokenize(&long).unwrap();
        assert_eq!(ids.len(), 64);
        assert_eq!((ids[62], ids[63]), (5, 1));

        let vb = unsafe {
            VarBuilder::from_mmaped_safetensors(
                &[snap(TEXT_REPO).join("model.safetensors")],
                DType::F32,
                &Device::Cpu,
            )
            .unwrap()
        };
        let reference = SiglipTextModel::new(&tiny(), vb).unwrap();
        let instr = [
            "pick up the black bowl",
            "open the drawer",
            "pick up the black bowl",
        ];
        let (l, e) = enc.encode(&instr).unwrap();
        assert_eq!(l.dims(), &[3, 64, 32]);
        assert_eq!(e.dims(), &[3, 32]);
        let stats = enc.cache_stats();
        assert_eq!((stats.misses, stats.hits, stats.entries), (2, 1, 2));
        let ids = Tensor::new(
            vec![
                enc.tokenize(instr[0]).unwrap(),
                enc.tokenize(instr[1]).unwrap(),
            ],
            &Device::Cpu,
        )
        .unwrap();
        let (rl, re) = reference.forward(&ids).unwrap();
        assert!(max_diff(&l.narrow(0, 0, 2).unwrap(), &rl) < 1e-6);
        assert!(max_diff(&e.narrow(0, 0, 2).unwrap(), &re) < 1e-6);
        assert!(max_diff(&e.get(0).unwrap(), &e.get(2).unwrap()) == 0.0);
        // Second call: all from the cache, same values.
        let (l2, e2) = enc.encode(&["open the drawer"]).unwrap();
        let stats = enc.cache_stats();
        assert_eq!((stats.misses, stats.hits, stats.entries), (2, 2, 2));
        assert!(max_diff(&l2.get(0).unwrap(), &l.get(1).unwrap()) == 0.0);
        assert!(max_diff(&e2.get(0).unwrap(), &e.get(1).unwrap()) == 0.0);
        let (l0, e0) = enc.encode(&[]).unwrap();
        assert_eq!(
            (l0.dims(), e0.dims()),
            (&[0usize, 64, 32][..], &[0usize, 32][..])
        );

        // ResNet through the same env-driven resolution.
        let res_src = WeightSource::hub(RESNET_REPO, "main");
        let (trunk, vm) = load_resnet18(&res_src, &Device::Cpu).unwrap();
        let file = snap(RESNET_REPO).join("model.safetensors");
        let stored = candle_core::safetensors::load(&file, &Device::Cpu).unwrap();
        for (k, v) in vm.data().lock().unwrap().iter() {
            assert!(max_diff(v.as_tensor(), &stored[k]) == 0.0, "{k}");
        }
        let vm2 = VarMap::new();
        let t2 =
            ResNet18Trunk::new(VarBuilder::from_varmap(&vm2, DType::F32, &Device::Cpu).pp("enc"))
                .unwrap();
        let report = init_resnet18(&vm2, "enc", &res_src).unwrap();
        assert_eq!(report.loaded, 75);
        let x = Tensor::randn(0f32, 1., (1, 3, 32, 32), &Device::Cpu).unwrap();
        assert!(
            max_diff(
                &trunk.forward_t(&x, false).unwrap(),
                &t2.forward_t(&x, false).unwrap()
            ) == 0.0
        );

        // Offline and missing: the clear error, through the public functions.
        let err = resolve(&text_src, &["spiece.model"]).unwrap_err();
        assert!(matches!(err, HubError::OfflineMissing { .. }), "{err}");
        let err = load_text_encoder(&WeightSource::hub("org/not-cached", "main"), &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("org/not-cached") && err.contains("model.safetensors"),
            "{err}"
        );
        assert!(
            err.contains(&root.join("hub").display().to_string()),
            "{err}"
        );
        // Dir source with the same public loader.
        let enc2 = load_text_encoder(&WeightSource::Dir(snap(TEXT_REPO)), &Device::Cpu).unwrap();
        let (_, e3) = enc2.encode(&["open the drawer"]).unwrap();
        assert!(max_diff(&e3.get(0).unwrap(), &e.get(1).unwrap()) == 0.0);
    }
}
