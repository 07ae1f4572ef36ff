//! `gct-infer eval`: the paper's metrics on data sets with ground-truth poses
//! (OANet-format HDF5 files, directories of `.npz` pairs), per method, in one table.

use std::fs::File;
use std::io::{BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use gctnet::dataset::{Dataset, Pair};
use gctnet::eval::{Evaluator, Method, MethodSummary, PairRecord};
use gctnet::Error;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Map, Value};

use super::{load, ModelArgs, RobustArgs, Usage};

const EXAMPLE: &str = "Examples:
  gct-infer eval testdata/stereo_pairs testdata/synthetic_heldout
  gct-infer eval yfcc-sift-2000-test.hdf5 --weights model.safetensors --json
  gct-infer eval sun3d-sift-2000-test.hdf5 --limit 500 --output per_pair.csv";

#[derive(Args, Debug)]
#[command(after_help = EXAMPLE)]
pub struct EvalArgs {
    /// OANet-format HDF5 files (groups xs, ys, Rs, ts) or directories of .npz pairs
    /// (xs [N, 4], R [3, 3], t [3], labels [N] or ys [N]).
    #[arg(value_name = "DATA", required = true)]
    data: Vec<PathBuf>,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    robust: RobustArgs,
    /// Comma-separated methods, reported in this order: network+robust (the default
    /// pose of `gct-infer`), network (the authors' evaluation pose), robust (no network);
    /// for pairs with intrinsics also network+fundamental and fundamental (the robust F
    /// in pixels, then E = K2^T F K1 and its pose: the authors' F-mode evaluation).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "network+robust,network,robust"
    )]
    methods: Vec<String>,
    /// Print the summary as one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Also write one row per pair, method and seed to a .json or .csv file.
    #[arg(long, short, value_name = "FILE")]
    output: Option<PathBuf>,
    /// Evaluate only the first K pairs of each DATA.
    #[arg(long, value_name = "K")]
    limit: Option<usize>,
    /// Run the randomised methods with seeds 0 .. K-1 and report each metric's mean and
    /// standard deviation over them.
    #[arg(long, value_name = "K", default_value_t = 1)]
    seeds: usize,
    /// Count pairs that cannot be evaluated (bad shape or dtype, unreadable, too few
    /// correspondences) and go on, instead of stopping at the first.
    #[arg(long)]
    skip_bad: bool,
}

/// A mistake in the flags (exit code 2).
fn usage(message: String) -> anyhow::Error {
    anyhow::Error::new(Usage(message))
}

/// Where the per-pair rows go, written and flushed as they come, so that memory stays flat
/// and an interrupted run loses no finished row.
enum Rows {
    Json(BufWriter<File>, bool),
    Csv(BufWriter<File>),
}

const CSV_HEADER: &str =
    "data,pair,method,seed,n,labelled,predicted,err_q_deg,err_t_deg,failed,precision,recall,f1,ms";

impl Rows {
    fn create(path: &Path) -> Result<Self> {
        let file =
            File::create(path).with_context(|| format!("{}: cannot create", path.display()))?;
        let mut w = BufWriter::new(file);
        if path.extension().is_some_and(|e| e == "csv") {
            writeln!(w, "{CSV_HEADER}")?;
            Ok(Rows::Csv(w))
        } else {
            write!(w, "[")?;
            Ok(Rows::Json(w, true))
        }
    }

    fn write(&mut self, data: &Path, pair: &str, r: &PairRecord) -> Result<()> {
        match self {
            Rows::Csv(w) => {
                let quote = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
                writeln!(
                    w,
                    "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                    quote(&data.display().to_string()),
                    quote(pair),
                    r.method,
                    r.seed,
                    r.n,
                    r.labelled,
                    r.predicted,
                    r.err_q.to_degrees(),
                    r.err_t.to_degrees(),
                    r.failed,
                    r.prf.precision,
                    r.prf.recall,
                    r.prf.f1,
                    r.ms
                )?;
            }
            Rows::Json(w, first) => {
                let row = json!({
                    "data": data.display().to_string(),
                    "pair": pair,
                    "method": r.method.name(),
                    "seed": r.seed,
                    "n": r.n,
                    "labelled": r.labelled,
                    "predicted": r.predicted,
                    "err_q_deg": r.err_q.to_degrees(),
                    "err_t_deg": r.err_t.to_degrees(),
                    "failed": r.failed,
                    "precision": r.prf.precision,
                    "recall": r.prf.recall,
                    "f1": r.prf.f1,
                    "ms": r.ms,
                });
                write!(w, "{}\n  {row}", if *first { "" } else { "," })?;
                *first = false;
            }
        }
        // Each row reaches the file as it is computed: a run that stops early keeps every
        // row before it (a JSON file then lacks its closing `]`).
        match self {
            Rows::Csv(w) | Rows::Json(w, _) => w.flush()?,
        }
        Ok(())
    }

    fn finish(self) -> Result<()> {
        match self {
            Rows::Csv(mut w) => w.flush()?,
            Rows::Json(mut w, _) => {
                writeln!(w, "\n]")?;
                w.flush()?;
            }
        }
        Ok(())
    }
}

fn parse_methods(names: &[String]) -> Result<Vec<Method>> {
    let mut methods = Vec::new();
    for name in names {
        let Some(m) = Method::from_name(name.trim()) else {
            let all: Vec<&str> = Method::ALL
                .iter()
                .chain(&Method::FUNDAMENTAL)
                .map(|m| m.name())
                .collect();
            return Err(usage(format!(
                "--methods: unknown method `{name}` (choose from {})",
                all.join(", ")
            )));
        };
        if !methods.contains(&m) {
            methods.push(m);
        }
    }
    if methods.is_empty() {
        return Err(usage("--methods: name at least one method".to_owned()));
    }
    Ok(methods)
}

/// A summary value for JSON: counts as integers, the rest as numbers (NaN as null).
fn number(key: &str, v: f64) -> Value {
    if key == "failures" && v.fract() == 0.0 && v >= 0.0 {
        json!(v as u64)
    } else {
        serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)
    }
}

fn summary_json(pairs: usize, summaries: &[MethodSummary]) -> Value {
    let mut methods = Map::new();
    for s in summaries {
        let mut m = Map::new();
        for (k, v) in s.mean.fields() {
            m.insert(k.to_owned(), number(k, v));
        }
        if s.method.is_randomised() && s.seeds > 1 {
            m.insert("seeds".to_owned(), json!(s.seeds));
            let std: Map<String, Value> = s
                .std
                .fields()
                .into_iter()
                .map(|(k, v)| (k.to_owned(), number("", v)))
                .collect();
            m.insert("std".to_owned(), Value::Object(std));
        }
        methods.insert(s.method.name().to_owned(), Value::Object(m));
    }
    json!({ "pairs": pairs, "methods": methods })
}

fn table(data: &[PathBuf], pairs: usize, skipped: usize, summaries: &[MethodSummary]) -> String {
    let names: Vec<String> = data.iter().map(|p| p.display().to_string()).collect();
    let mut out = format!("{} pairs from {}", pairs, names.join(", "));
    if skipped > 0 {
        out += &format!(" ({skipped} skipped)");
    }
    out += "\n\n";
    out +=
        &format!(
        "{:<20} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>9} {:>9} {:>8} {:>8}\n",
        "method", "mAP@5", "mAP@10", "mAP@20", "AUC@5", "AUC@10", "AUC@20", "P", "R", "F1",
        "med err_q", "med err_t", "failures", "ms/pair"
    );
    for s in summaries {
        let m = &s.mean;
        out += &format!(
            "{:<20} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>8.2}° {:>8.2}° {:>8} {:>8.1}\n",
            s.method.name(), m.map5, m.map10, m.map20, m.auc5, m.auc10, m.auc20,
            m.precision, m.recall, m.f1, m.median_err_q, m.median_err_t, m.failures, m.ms_per_pair
        );
        if s.seeds > 1 {
            let d = &s.std;
            out += &format!(
                "{:<20} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>8.2}° {:>8.2}° {:>8.1} {:>8.1}\n",
                format!("  ± ({} seeds)", s.seeds), d.map5, d.map10, d.map20, d.auc5, d.auc10,
                d.auc20, d.precision, d.recall, d.f1, d.median_err_q, d.median_err_t,
                d.failures, d.ms_per_pair
            );
        }
    }
    out += "\nmAP@X: the authors' mean accuracy over 5-degree bins of max(err_q, err_t) up to X;\n\
            AUC@X: exact area under the pose-error curve up to X degrees; P/R/F1: inliers\n\
            against the labels, per pair then averaged; failures count as (180, 90) degrees.\n";
    if let Some(mib) = super::bench::peak_rss_mib() {
        out += &format!("peak resident memory: {mib:.0} MiB\n");
    }
    out
}

/// A pair-level dataset error that `--skip-bad` may pass over.
fn skippable(e: &Error) -> bool {
    matches!(e, Error::Dataset(d) if d.is_pair_error())
}

pub fn run(args: &EvalArgs) -> Result<()> {
    let methods = parse_methods(&args.methods)?;
    if args.seeds == 0 {
        return Err(usage("--seeds must be at least 1".to_owned()));
    }
    if let Some(path) = &args.output {
        if !matches!(
            path.extension().and_then(|e| e.to_str()),
            Some("json" | "csv")
        ) {
            return Err(usage(format!(
                "--output {}: the file name must end in .json or .csv",
                path.display()
            )));
        }
    }
    let mut datasets = Vec::new();
    for path in &args.data {
        datasets.push(Dataset::open(path)?);
    }
    let evaluator = Evaluator::new(load(&args.model)?.build()?, &methods, args.seeds)?
        .with_robust_options(args.robust.options(0)?)
        .with_fundamental_options(args.robust.fundamental_options(0)?);
    let counts: Vec<usize> = datasets
        .iter()
        .map(|d| args.limit.map_or(d.len(), |k| k.min(d.len())))
        .collect();
    let total: usize = counts.iter().sum();
    let bar = if std::io::stderr().is_terminal() && total > 1 {
        let bar = ProgressBar::new(total as u64);
        if let Ok(style) = ProgressStyle::with_template(
            "{wide_bar} {pos}/{len} pairs, {elapsed} elapsed, ETA {eta}",
        ) {
            bar.set_style(style);
        }
        bar
    } else {
        ProgressBar::hidden()
    };
    let mut rows = args.output.as_deref().map(Rows::create).transpose()?;
    let mut records = Vec::new();
    let (mut pairs, mut skipped) = (0usize, 0usize);
    for (data, &count) in datasets.iter_mut().zip(&counts) {
        for i in 0..count {
            bar.inc(1);
            let result = data
                .read(i)
                .map_err(Error::from)
                .and_then(|pair: Pair| Ok((evaluator.evaluate(&pair)?, pair.name)));
            let (recs, name) = match result {
                Ok(ok) => ok,
                Err(e) if args.skip_bad && skippable(&e) => {
                    skipped += 1;
                    bar.suspend(|| eprintln!("skipped: {e}"));
                    continue;
                }
                Err(e) => {
                    bar.abandon();
                    return Err(match e {
                        Error::Dataset(_) => e.into(),
                        e => anyhow::Error::new(e)
                            .context(format!("{}, pair {i}", data.path().display())),
                    });
                }
            };
            if let Some(rows) = rows.as_mut() {
                for r in &recs {
                    rows.write(data.path(), &name, r)?;
                }
            }
            records.extend(recs);
            pairs += 1;
        }
    }
    bar.finish_and_clear();
    if let Some(rows) = rows {
        rows.finish()?;
    }
    if pairs == 0 {
        anyhow::bail!("no pair could be evaluated ({skipped} skipped)");
    }
    let summaries = evaluator.summarise(&records);
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&summary_json(pairs, &summaries))?
        );
    } else {
        print!("{}", table(&args.data, pairs, skipped, &summaries));
    }
    if skipped > 0 && args.json {
        eprintln!("{skipped} pairs skipped");
    }
    Ok(())
}
