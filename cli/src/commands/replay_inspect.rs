//! `vlngpt replay info|ls|show|stats|dump|verify`: looking inside replay, either a live
//! shard over gRPC (`--endpoint`, several allowed) or a shard's segment directory offline
//! (`--dir`, no server needed; nothing is ever modified).

use std::io::Write;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use vlngpt_common::dataset::{DataSource, NavData};
use vlngpt_common::plot::{draw_bar_charts, BarChart};
use vlngpt_replay::client::ShardInspector;
use vlngpt_replay::inspect::{self, Entry, Filter, Summary, Totals};

use super::security::SecurityArgs;

/// Where the trajectories are read from.
#[derive(Debug, Clone, Args)]
pub struct SourceArgs {
    /// Live shards (`host:port`), comma separated.
    #[arg(long, value_delimiter = ',', required_unless_present = "dir", conflicts_with = "dir")]
    pub endpoint: Vec<String>,
    /// A shard's segment directory, read offline without a server.
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Deadline of each call to a live shard, in seconds.
    #[arg(long, default_value_t = 60)]
    pub timeout: u64,
    /// TLS and token of the live shards.
    #[command(flatten)]
    pub security: SecurityArgs,
}

/// Success filter.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum OutcomeFilter {
    /// Only successful episodes.
    Success,
    /// Only failed episodes.
    Failure,
}

/// Where a trajectory came from.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum OriginFilter {
    /// Expert demonstrations seeded by the learner.
    Demo,
    /// Actor rollouts.
    Policy,
}

/// Which trajectories.
#[derive(Debug, Clone, Default, Args)]
pub struct FilterArgs {
    /// Lowest policy version.
    #[arg(long)]
    pub min_version: Option<u64>,
    /// Highest policy version.
    #[arg(long)]
    pub max_version: Option<u64>,
    /// Only successes or only failures.
    #[arg(long, value_enum)]
    pub outcome: Option<OutcomeFilter>,
    /// Lowest total return.
    #[arg(long, allow_negative_numbers = true)]
    pub min_return: Option<f32>,
    /// Highest total return.
    #[arg(long, allow_negative_numbers = true)]
    pub max_return: Option<f32>,
    /// One instruction id.
    #[arg(long)]
    pub instr_id: Option<String>,
    /// Only demonstrations or only actor rollouts.
    #[arg(long, value_enum)]
    pub origin: Option<OriginFilter>,
    /// Most trajectories (per shard when live).
    #[arg(long)]
    pub limit: Option<usize>,
}

impl FilterArgs {
    fn filter(&self) -> Filter {
        Filter {
            min_policy_version: self.min_version,
            max_policy_version: self.max_version,
            success: self.outcome.map(|o| matches!(o, OutcomeFilter::Success)),
            min_return: self.min_return,
            max_return: self.max_return,
            instr_id: self.instr_id.clone(),
            offline: self.origin.map(|o| matches!(o, OriginFilter::Demo)),
            limit: self.limit,
            id: None,
        }
    }
}

/// Arguments of `replay info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// The shard(s).
    #[command(flatten)]
    pub source: SourceArgs,
}

/// Arguments of `replay ls`.
#[derive(Debug, Args)]
pub struct LsArgs {
    /// The shard(s).
    #[command(flatten)]
    pub source: SourceArgs,
    /// Which trajectories.
    #[command(flatten)]
    pub filter: FilterArgs,
}

/// Arguments of `replay show`.
#[derive(Debug, Args)]
pub struct ShowArgs {
    /// The trajectory: `<actor_id>:<sequence>` as `ls` prints it, or an episode id.
    pub id: String,
    /// The shard(s).
    #[command(flatten)]
    pub source: SourceArgs,
    /// Data directory for instruction texts (R2R layout); without it the embedded
    /// environment is used.
    #[arg(long, env = "VLNGPT_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// Seed of the embedded environment.
    #[arg(long, default_value_t = vlngpt_common::embedded::EmbeddedConfig::default().seed)]
    pub env_seed: u64,
}

/// Arguments of `replay stats`.
#[derive(Debug, Args)]
pub struct StatsArgs {
    /// The shard(s).
    #[command(flatten)]
    pub source: SourceArgs,
    /// Which trajectories.
    #[command(flatten)]
    pub filter: FilterArgs,
    /// Where the histograms are drawn (`.png`; an `.svg` is written beside it).
    #[arg(long, default_value = "replay_stats.png")]
    pub out: PathBuf,
}

/// Arguments of `replay dump`.
#[derive(Debug, Args)]
pub struct DumpArgs {
    /// The shard(s).
    #[command(flatten)]
    pub source: SourceArgs,
    /// Which trajectories.
    #[command(flatten)]
    pub filter: FilterArgs,
    /// JSONL file to write (standard output when omitted).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Arguments of `replay verify`.
pub use vlngpt_replay::cli::VerifyArgs;

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("starting the runtime")
}

fn inspectors(endpoints: &[String], security: &SecurityArgs, timeout: Duration) -> anyhow::Result<Vec<ShardInspector>> {
    let security = security.settings().map_err(anyhow::Error::msg)?.client()?;
    endpoints.iter().map(|e| ShardInspector::new(e, timeout, &security).map_err(anyhow::Error::from)).collect()
}

/// Hands each trajectory that passes `filter` to `visit`, oldest first (per shard), until
/// `visit` breaks: streamed from the segment directory `dir` when given (one decoded
/// trajectory at a time, whatever the log's size; damaged segments are warned about on
/// standard error at the end), else scanned from the live shards at `endpoints`.
pub fn for_each_entry(
    dir: Option<&Path>,
    endpoints: &[String],
    security: &SecurityArgs,
    timeout: Duration,
    filter: &Filter,
    mut visit: impl FnMut(Entry) -> anyhow::Result<ControlFlow<()>>,
) -> anyhow::Result<()> {
    if let Some(dir) = dir {
        // the visitor's own failure (a closed pipe) is reported as it is, not as a read error
        let mut failed = None;
        let log = inspect::visit_log(dir, filter, |e| {
            Ok::<_, vlngpt_replay::Error>(visit(e).unwrap_or_else(|e| {
                failed = Some(e);
                ControlFlow::Break(())
            }))
        });
        if let Some(e) = failed {
            return Err(e);
        }
        let log = log.with_context(|| format!("reading {}", dir.display()))?;
        for s in log.segments.iter().filter(|s| !s.is_clean()) {
            eprintln!("warning: {} is damaged (run `vlngpt replay verify --dir {}`)", s.path.display(), dir.display());
        }
        return Ok(());
    }
    let rt = runtime()?;
    rt.block_on(async {
        for shard in inspectors(endpoints, security, timeout)? {
            for e in shard.scan(filter).await? {
                if visit(e)?.is_break() {
                    return Ok(());
                }
            }
        }
        Ok(())
    })
}

/// The trajectories that pass `filter`, oldest first (per shard), all in memory (see
/// [`for_each_entry`], which streams them).
pub fn load_entries(
    dir: Option<&Path>,
    endpoints: &[String],
    security: &SecurityArgs,
    timeout: Duration,
    filter: &Filter,
) -> anyhow::Result<Vec<Entry>> {
    let mut out = Vec::new();
    for_each_entry(dir, endpoints, security, timeout, filter, |e| {
        out.push(e);
        Ok(ControlFlow::Continue(()))
    })?;
    Ok(out)
}

fn each_entry(
    source: &SourceArgs,
    filter: &Filter,
    visit: impl FnMut(Entry) -> anyhow::Result<ControlFlow<()>>,
) -> anyhow::Result<()> {
    let timeout = Duration::from_secs(source.timeout);
    for_each_entry(source.dir.as_deref(), &source.endpoint, &source.security, timeout, filter, visit)
}

fn print_totals(t: &Totals) {
    let (lo, hi) = t.versions.unwrap_or((0, 0));
    println!("  trajectories        {} ({} demonstrations, {} successes)", t.count, t.offline, t.successes);
    println!("  steps               {}", t.steps);
    println!("  compressed bytes    {} (ratio {:.2})", t.compressed_bytes, t.compression_ratio());
    println!("  policy versions     {lo} .. {hi}");
}

/// Runs `replay info`.
pub fn info(args: &InfoArgs) -> anyhow::Result<ExitCode> {
    if let Some(dir) = &args.source.dir {
        let mut totals = Totals::default();
        let log = inspect::visit_log(dir, &Filter::default(), |e| {
            totals.add(&e);
            Ok::<_, vlngpt_replay::Error>(ControlFlow::Continue(()))
        })
        .with_context(|| format!("reading {}", dir.display()))?;
        println!("replay log {} (offline)", dir.display());
        println!("  segments            {}", log.segments.len());
        println!("  bytes on disk       {}", log.bytes_on_disk);
        println!("  bytes in memory     {} once loaded (compressed trajectories)", totals.compressed_bytes);
        println!("  duplicate records   {}", log.duplicates);
        print_totals(&totals);
        let damaged: Vec<_> = log.segments.iter().filter(|s| !s.is_clean()).collect();
        println!("  damaged segments    {}", damaged.len());
        println!("  (insert and sample counters live in the server: ask it with --endpoint)");
        return Ok(ExitCode::SUCCESS);
    }
    let rt = runtime()?;
    rt.block_on(async {
        let source = &args.source;
        for shard in inspectors(&source.endpoint, &source.security, Duration::from_secs(source.timeout))? {
            let i = shard.info().await?;
            println!("replay shard {} (live)", i.shard);
            println!("  trajectories        {} of {}", i.size, i.capacity);
            println!("  bytes decoded       {} of {}", i.decoded_bytes, i.capacity_bytes);
            println!("  bytes in memory     {} compressed", i.bytes_in_memory);
            if !i.log_writable {
                println!("  log                 NOT WRITABLE: {} (inserts refused)", i.log_error);
            }
            println!("  bytes on disk       {} in {} segment(s)", i.bytes_on_disk, i.segments);
            println!("  compression ratio   {:.2}", i.compression_ratio);
            println!(
                "  inserts             {} ({} duplicates dropped, {} waited)",
                i.inserts, i.duplicates, i.insert_waits
            );
            println!("  samples             {} ({} waited)", i.samples, i.sample_waits);
            println!("  evictions           {}", i.evictions);
            println!("  policy versions     {} .. {}", i.oldest_policy_version, i.newest_policy_version);
        }
        Ok::<_, anyhow::Error>(())
    })?;
    Ok(ExitCode::SUCCESS)
}

/// Runs `replay ls`.
pub fn ls(args: &LsArgs) -> anyhow::Result<ExitCode> {
    let header = || {
        println!(
            "{:<36} {:>20} {:>7} {:<12} {:<14} {:>5} {:>8} {:>7} {:>6} {:>7}",
            "id", "episode", "version", "instr_id", "scan", "steps", "return", "success", "demo", "bytes"
        )
    };
    // rows are printed as they are read; the header with the first one (or at the end)
    let mut found = 0u64;
    each_entry(&args.source, &args.filter.filter(), |e| {
        if found == 0 {
            header();
        }
        found += 1;
        let r = &e.record;
        println!(
            "{:<36} {:>20} {:>7} {:<12} {:<14} {:>5} {:>8.2} {:>7} {:>6} {:>7}",
            e.key(),
            r.episode_id,
            r.policy_version,
            r.instr_id,
            r.scan,
            r.steps.len(),
            r.outcome.total_return,
            if r.outcome.success { "yes" } else { "no" },
            if r.offline { "yes" } else { "no" },
            e.compressed_bytes
        );
        Ok(ControlFlow::Continue(()))
    })?;
    if found == 0 {
        header();
    }
    println!("{found} trajectories");
    Ok(ExitCode::SUCCESS)
}

fn instruction_text(args: &ShowArgs, scan: &str, instr_id: &str) -> Option<String> {
    if args.data_dir.is_none() && !scan.starts_with(&vlngpt_common::embedded::scan_prefix(args.env_seed)) {
        // not a house of the embedded environment: generating it (a few hundred MB) would
        // not find the text
        return None;
    }
    let data = NavData::load(&DataSource::from_args(args.data_dir.as_deref(), args.env_seed)).ok()?;
    data.split_names().iter().filter_map(|s| data.paths(s).ok()).flatten().find_map(|p| {
        let (path_id, k) = instr_id.rsplit_once('_')?;
        let k: usize = k.parse().ok()?;
        (p.path_id.to_string() == path_id).then(|| p.instructions.get(k).cloned()).flatten()
    })
}

/// Runs `replay show`.
pub fn show(args: &ShowArgs) -> anyhow::Result<ExitCode> {
    let by_id = Filter { id: Some(args.id.clone()), limit: Some(1), ..Filter::default() };
    let mut found = None;
    each_entry(&args.source, &by_id, |e| {
        found = Some(e);
        Ok(ControlFlow::Break(()))
    })?;
    let Some(e) = found else {
        bail!(
            "no trajectory '{}' in replay (ids are `<actor_id>:<sequence>` or episode ids; see `replay ls`)",
            args.id
        );
    };
    let r = &e.record;
    let rtg = r.returns_to_go();
    println!("trajectory {} (episode {})", e.key(), r.episode_id);
    println!("  instruction {} in scan {}", r.instr_id, r.scan);
    match instruction_text(args, &r.scan, &r.instr_id) {
        Some(text) => println!("  \"{text}\""),
        None => println!("  (instruction text not in this data source: pass --data-dir)"),
    }
    println!(
        "  policy version {}{}, conditioned on return {:.2}",
        r.policy_version,
        if r.offline { " (demonstration)" } else { "" },
        r.target_return
    );
    println!(
        "  outcome: {}, navigation error {:.2} m, path length {:.2} m, return {:.2}",
        if r.outcome.success { "success" } else { "failure" },
        r.outcome.nav_error,
        r.outcome.path_length,
        r.outcome.total_return
    );
    println!("  {} bytes compressed, {} raw, segment {}", e.compressed_bytes, e.raw_bytes, e.segment);
    println!();
    println!(
        "{:>4}  {:<34} {:>8} {:<40} {:>8} {:>7} {:>8} {:>8}",
        "t", "viewpoint", "heading", "action", "reward", "rtg", "logp", "entropy"
    );
    for (t, (s, g)) in r.steps.iter().zip(&rtg).enumerate() {
        let action = match s.action {
            0 => "STOP".to_string(),
            a => s.candidates.get(a as usize - 1).map_or_else(|| format!("#{a} (?)"), |c| format!("-> {c}")),
        };
        println!(
            "{t:>4}  {:<34} {:>8.2} {:<40} {:>8.3} {:>7.3} {:>8.3} {:>8.3}",
            s.viewpoint, s.heading, action, s.reward, g, s.log_prob, s.entropy
        );
        println!("        candidates: STOP, {}", s.candidates.join(", "));
    }
    Ok(ExitCode::SUCCESS)
}

/// Runs `replay stats`.
pub fn stats(args: &StatsArgs) -> anyhow::Result<ExitCode> {
    // a few numbers per trajectory, not the trajectories
    let mut totals = Totals::default();
    let mut found = Vec::new();
    each_entry(&args.source, &args.filter.filter(), |e| {
        totals.add(&e);
        found.push(Summary::of(&e));
        Ok(ControlFlow::Continue(()))
    })?;
    println!("{} trajectories", found.len());
    print_totals(&totals);
    let hists = inspect::histograms(&found);
    for h in &hists {
        print!("{}", inspect::render_text(h, 40));
    }
    println!("by policy version");
    for (v, n) in inspect::by_version(&found) {
        println!("  {v:>6}  {n}");
    }
    let charts: Vec<BarChart> = hists
        .into_iter()
        .map(|h| BarChart { x_label: h.title.clone(), title: h.title, edges: h.edges, counts: h.counts })
        .collect();
    draw_bar_charts(&args.out, &charts)?;
    let svg = args.out.with_extension("svg");
    draw_bar_charts(&svg, &charts)?;
    println!("histograms drawn in {} and {}", args.out.display(), svg.display());
    Ok(ExitCode::SUCCESS)
}

/// Runs `replay dump`. Each line carries the policy lag against the newest version among
/// the dumped trajectories: a segment directory is read twice (the first time for that
/// version), one trajectory at a time either way; live shards are scanned once.
pub fn dump(args: &DumpArgs) -> anyhow::Result<ExitCode> {
    let filter = args.filter.filter();
    let mut scanned = None;
    let newest = if args.source.dir.is_some() {
        let mut newest = 0;
        each_entry(&args.source, &filter, |e| {
            newest = newest.max(e.record.policy_version);
            Ok(ControlFlow::Continue(()))
        })?;
        newest
    } else {
        let found = load_entries(
            None,
            &args.source.endpoint,
            &args.source.security,
            Duration::from_secs(args.source.timeout),
            &filter,
        )?;
        let newest = found.iter().map(|e| e.record.policy_version).max().unwrap_or(0);
        scanned = Some(found);
        newest
    };
    let mut out: Box<dyn Write> = match &args.out {
        Some(p) => Box::new(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => Box::new(std::io::BufWriter::new(std::io::stdout().lock())),
    };
    let mut written = 0u64;
    let mut write = |e: &Entry| -> anyhow::Result<()> {
        writeln!(out, "{}", inspect::to_json(e, newest)).context("writing the dump")?;
        written += 1;
        Ok(())
    };
    match scanned {
        Some(found) => found.iter().try_for_each(&mut write)?,
        None => each_entry(&args.source, &filter, |e| write(&e).map(|()| ControlFlow::Continue(())))?,
    }
    out.flush().context("writing the dump")?;
    if let Some(p) = &args.out {
        eprintln!("{written} trajectories written to {}", p.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// Runs `replay verify` (also `vlngpt-replay verify`, in the replay image).
pub fn verify(args: &VerifyArgs) -> anyhow::Result<ExitCode> {
    let clean = vlngpt_replay::cli::verify(args).with_context(|| format!("reading {}", args.dir.display()))?;
    Ok(if clean { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
