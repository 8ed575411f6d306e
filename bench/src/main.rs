//! The `confmerge` command.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

use confmerge_baselines::{merge_policy_names, policy_names};
use confmerge_bench::*;
use confmerge_env::{Recording, RenderOptions, ScenarioConfig};

#[derive(Parser, Debug)]
#[command(
    name = "confmerge",
    version,
    about = "Safe merging in mixed traffic with confidence: simulate, train, calibrate, evaluate"
)]
struct Cli {
    /// Scenario config (.toml or .json): its keys override those of `--scenario`.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[arg(long, global = true, help = format!("Named scenario, one of: {} [default: paper]", confmerge_env::preset_names().join(", ")))]
    scenario: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Prints the scenario as TOML that `--config` reads back, every key with its
    /// documentation as a comment (with `--scenario NAME`, that preset's values; with
    /// `--config FILE`, the file over them).
    Config {
        /// Print the values in effect (the defaults, or the preset and file given); the only
        /// mode for now, named so that the command says what it prints.
        #[arg(long)]
        defaults: bool,
    },
    /// The whole reproduction: simulate, train, calibrate, open-loop coverage, closed-loop sweep.
    Reproduce {
        /// Output folder; `results` holds the committed reference run, which this rewrites
        /// byte for byte the same on an unchanged revision.
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// A small version for tests and CI.
        #[arg(long)]
        quick: bool,
        /// Pool late calibration cells until each holds at least this many scores (0: the
        /// paper's per-step table, no pooling).
        #[arg(long, default_value_t = 0)]
        pool_min: usize,
        /// Run one stage alone from the files the stages before it left: a scenario's
        /// (simulate, train, calibrate+coverage, platoons+online, sweep, risk, figures, ngsim; of
        /// `--scenario`, default paper, in the folder the suite gives it) or the suite's (shift,
        /// shield, tables).
        #[arg(long, value_name = "NAME")]
        stage: Option<String>,
    },
    /// Open-loop coverage on recorded data: train, calibrate and test on a seeded split of its
    /// vehicles, or test on the vehicles of `--test`. The data: real NGSIM US-101 (`--ngsim`) or
    /// a data set file of another simulator's episodes (`--dataset`, as `python -m
    /// confmerge.highway collect` writes), which also writes `model.json` and `calibration.bin`
    /// for closed-loop runs.
    Coverage {
        /// The NGSIM US-101 recording (CSV with the columns Vehicle_ID, Frame_ID, Global_Time,
        /// local_y(m), v_Vel(m), Space_Headway(m), in metres and m/s).
        #[arg(long, required_unless_present = "dataset", conflicts_with = "dataset")]
        ngsim: Option<PathBuf>,
        /// A data set file (JSON, `Dataset`): HDV trajectories recorded in another simulator.
        #[arg(long)]
        dataset: Option<PathBuf>,
        /// Label of the data set's files and rows (`<label>_coverage.csv`); `ngsim` for `--ngsim`.
        #[arg(long, default_value = "highway")]
        label: String,
        /// Also measure, on the test split, a model made elsewhere with its own calibration:
        /// `NAME=DIR` (DIR holds `model.json` and `calibration.bin`); repeatable.
        #[arg(long, value_name = "NAME=DIR")]
        deploy: Vec<String>,
        /// With `--dataset`: also write `model.json` and `calibration.bin` into `--out`, which
        /// `sweep --model-dir` and Python's `model_dir=` build policies from.
        #[arg(long, requires = "dataset")]
        toolbox: bool,
        /// A separate test file in the same format (vehicles never seen in training).
        #[arg(long)]
        test: Option<PathBuf>,
        /// Output folder (required: a default would overwrite the reference files in results/).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the train / calibration / test split of the vehicles.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// One episode: the episode row (merge record) on stdout; with `--out`, every vehicle every
    /// step as CSV and the policy's plan at every step in `<out>_plans.csv`; with `--video`, an
    /// animated GIF of the episode with the plan of every step.
    Simulate {
        /// Episode seed (the sweep's episodes are seeds 10000000, 10000001, ...).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "conformal", help = format!("Policy, one of: {}", policy_names().join(", ")))]
        policy: String,
        /// A policy parameter over its default, as NAME=VALUE (repeatable).
        #[arg(long = "param", value_parser = parse_param)]
        params: Vec<(String, f64)>,
        /// Miscoverage of the policy's bound, in (0, 1) (ignored by policies without one).
        #[arg(long, default_value_t = 0.1)]
        eps: f64,
        /// Folder with model.json and calibration.bin (from `reproduce`).
        #[arg(long, default_value = "results")]
        model_dir: PathBuf,
        /// Accept a model and calibration made for another scenario (a shift study).
        #[arg(long)]
        shift: bool,
        /// The recording's CSV file (the plans go beside it, in `<out>_plans.csv`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// An animated GIF of the episode (`.gif`; convert to `.mp4` with ffmpeg if needed).
        #[arg(long)]
        video: Option<PathBuf>,
        /// The video's frame rate, frames per simulated second (real time; at most 1 / dt).
        #[arg(long, default_value_t = 10.0)]
        fps: f64,
        /// The video's frame size, pixels, as WIDTHxHEIGHT.
        #[arg(long, default_value = "960x320", value_parser = parse_size)]
        size: (usize, usize),
        /// Metres of road across a frame (the view follows the CAV).
        #[arg(long, default_value_t = 100.0)]
        span: f64,
        /// Colour HDVs by their hidden mode (attentive / inattentive), which the CAV cannot see.
        #[arg(long)]
        show_modes: bool,
        /// One frame of the episode as a PNG (`--size`, `--span`, `--show-modes` apply), at
        /// `--frame-at` seconds.
        #[arg(long)]
        frame: Option<PathBuf>,
        /// The time of the `--frame`, s (the episode's last state if it ends before).
        #[arg(long, default_value_t = 5.0)]
        frame_at: f64,
    },
    /// The env step's speed beside highway-env's `merge-v0` measured in the same run: rounds
    /// alternate our step loop (the benchmark scenario: inflow on, 5 HDVs at reset, the constant
    /// action that merges, resets) and the Python peer, compared in simulated vehicle-seconds
    /// per second.
    EnvSpeed {
        /// Rounds of each, alternating (1 to 1000).
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        /// Seconds per round.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// A Python with highway-env installed (default: `CONFMERGE_PEER_PYTHON`, else the one
        /// `scripts/peer-venv` installs); without one only our env is timed.
        #[arg(long)]
        python: Option<PathBuf>,
        /// The peer's script.
        #[arg(long, default_value = "bench/peers/highway_env_merge.py")]
        peer_script: PathBuf,
    },
    /// Data-collection episodes of the scenario (the behaviour policy's, as `reproduce` trains
    /// on) written as a data set file (JSON), for `coverage --dataset` or one's own trainer.
    Collect {
        /// Data set file to write.
        #[arg(long)]
        out: PathBuf,
        /// Number of episodes.
        #[arg(long, default_value_t = 600)]
        episodes: u64,
        /// Seed of the first episode (the others follow it).
        #[arg(long, default_value_t = 0)]
        first_seed: u64,
    },
    /// The closed-loop sweep from a saved model and calibration.
    Sweep {
        #[arg(
            long,
            value_delimiter = ',',
            help = format!(
                "Policies, comma separated, of: {} [default: the merge policies, all but the shield study's agents: {}]",
                policy_names().join(","),
                merge_policy_names().join(",")
            )
        )]
        policies: Vec<String>,
        /// Miscoverages of the bounded policies, comma separated, each in (0, 1).
        #[arg(long, value_delimiter = ',', default_value = "0.1,0.05,0.01")]
        eps: Vec<f64>,
        /// Episodes per cell: seeds `--first-seed` onwards (at most 10,000,000).
        #[arg(long, default_value_t = 1000)]
        seeds: usize,
        /// The first episode seed (the test seeds start at 10000000; the parameters of the
        /// space-safe planner were chosen on seeds 30000000 onwards).
        #[arg(long, default_value_t = confmerge_bench::SWEEP_SEED_BASE)]
        first_seed: u64,
        /// Folder with model.json and calibration.bin (from `reproduce`).
        #[arg(long, default_value = "results")]
        model_dir: PathBuf,
        /// Accept a model and calibration made for another scenario (a shift study; the summary
        /// says so).
        #[arg(long)]
        shift: bool,
        /// Output folder: tables, `cells/` (the resumable cache) and `run/` (timings).
        #[arg(long)]
        out: PathBuf,
    },
    /// Learn-then-Test risk calibration of the space-safe planner (`conformal-ltt` from
    /// `conformal-rss`): per eps, margin scales tested in a fixed sequence on calibration seeds
    /// 20000000 onwards, each certified when its episode risk (eq. (5) violation or collision)
    /// is <= eps with probability 1 - delta (delta 0.1); of the certified ones the fastest on the
    /// calibration episodes; then the chosen planner beside conformal, conformal-gated,
    /// conformal-rss and the oracle on the test seeds, and the online rule (`conformal-cdt`,
    /// conformal decision theory: the scale moved by 0.05 (loss - eps) after each test episode,
    /// in seed order, starting from the chosen one). Certifying eps 0.01 at delta 0.1 needs at
    /// least 230 episodes per setting (0.99^230 < 0.1).
    /// Writes `risk.csv`, `risk_online.csv`, `risk.md` and the sweep's tables to `--out`.
    Risk {
        /// Episode risks, comma separated, each in (0, 1).
        #[arg(long, value_delimiter = ',', default_value = "0.1,0.05,0.01")]
        eps: Vec<f64>,
        /// Calibration episodes per tested setting.
        #[arg(long, default_value_t = confmerge_bench::DEFAULT_RISK_EPISODES)]
        episodes: usize,
        /// Test episodes: seeds `--first-seed` onwards.
        #[arg(long, default_value_t = 1000)]
        seeds: usize,
        /// The first test seed (10000000, the sweep's; the parameters of the space-safe planner
        /// were chosen on seeds 30000000 onwards). The `--episodes` calibration seeds from
        /// 20000000 are refused.
        #[arg(long, default_value_t = confmerge_bench::SWEEP_SEED_BASE)]
        first_seed: u64,
        /// A parameter of the calibrated planner (`conformal-rss`, as `conformal-ltt` and
        /// `conformal-cdt`) over its default, as NAME=VALUE (repeatable; every one but
        /// `margin_scale`, which the calibration chooses). The reference rows beside them
        /// (`conformal-rss` among them) keep their defaults; `risk.md` names the parameters.
        #[arg(long = "param", value_parser = parse_param)]
        params: Vec<(String, f64)>,
        /// Folder with model.json and calibration.bin (from `reproduce`).
        #[arg(long, default_value = "results")]
        model_dir: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
}

/// `NAME=VALUE` of `--param`.
/// `WIDTHxHEIGHT` in pixels (the renderer checks the range).
fn parse_size(text: &str) -> Result<(usize, usize), String> {
    let bad = || format!("expected WIDTHxHEIGHT in pixels, like 960x320, got `{text}`");
    let (w, h) = text.split_once(['x', 'X']).ok_or_else(bad)?;
    Ok((
        w.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    ))
}

fn parse_param(text: &str) -> Result<(String, f64), String> {
    let (name, value) = text
        .split_once('=')
        .ok_or_else(|| format!("expected NAME=VALUE, got `{text}`"))?;
    let value: f64 = value.parse().map_err(|e| format!("`{value}` is not a number: {e}"))?;
    Ok((name.trim().to_string(), value))
}

fn load_tools(scenario: ScenarioConfig, dir: &std::path::Path, shift: bool) -> Result<Toolbox, String> {
    let tools = Toolbox::load_for(scenario, dir, shift).map_err(|e| e.to_string())?;
    if let Some(note) = &tools.shift {
        eprintln!("{note}");
    }
    Ok(tools)
}

fn run(cli: Cli) -> Result<(), String> {
    check_threads().map_err(|e| e.to_string())?;
    let base = match &cli.scenario {
        Some(name) => (confmerge_env::preset(name).map_err(|e| e.to_string())?.build)(),
        None => ScenarioConfig::default(),
    };
    let scenario = match &cli.config {
        Some(p) => ScenarioConfig::from_path_over(&base, p).map_err(|e| e.to_string())?,
        None => base,
    };
    match cli.command {
        Command::Config { defaults: _ } => {
            let name = cli.scenario.as_deref().unwrap_or("paper");
            println!(
                "# confmerge scenario `{name}`{} (confmerge config --defaults); every key is optional:\n\
                 # a file given with --config overrides just the keys it names.\n",
                cli.config
                    .as_ref()
                    .map_or(String::new(), |p| format!(" with {}", p.display()))
            );
            print!("{}", scenario.to_commented_toml());
        }
        Command::Reproduce {
            out,
            quick,
            pool_min,
            stage,
        } => {
            let mut cfg = if quick {
                ReproduceConfig::quick(out)
            } else {
                ReproduceConfig::full(out)
            };
            cfg.pool_min = pool_min;
            if let Some(name) = stage {
                // One stage alone, in the folder the suite gives the scenario (`--out` for paper).
                let preset = cli.scenario.as_deref().unwrap_or("paper");
                cfg.out = confmerge_bench::reproduce::suite_dir(&cfg.out, preset);
                if preset != "paper" {
                    cfg.ngsim = None;
                }
                return confmerge_bench::reproduce::reproduce_stage(&cfg, &scenario, &name).map_err(|e| e.to_string());
            }
            // Every preset unless a scenario is chosen (then that one alone, into `--out`).
            let output = if cli.scenario.is_none() && cli.config.is_none() {
                reproduce_suite(&cfg)
            } else {
                reproduce(&cfg, &scenario)
            }
            .map_err(|e| e.to_string())?;
            println!("{}", output.markdown);
        }
        Command::Collect {
            out,
            episodes,
            first_seed,
        } => {
            let seeds = confmerge_bench::sweep::seed_range(first_seed, episodes).map_err(|e| e.to_string())?;
            let data = confmerge_predict::collect_dataset(&scenario, seeds).map_err(|e| e.to_string())?;
            data.save(&out).map_err(|e| e.to_string())?;
            eprintln!(
                "{episodes} episodes, {} HDV trajectories -> {}",
                data.len(),
                out.display()
            );
        }
        Command::Coverage {
            ngsim,
            dataset,
            label,
            deploy,
            toolbox,
            test,
            out,
            seed,
        } => {
            // A label is a name: checked before any file is read.
            confmerge_bench::output::check_name("--label", &label).map_err(|e| e.to_string())?;
            let train = confmerge_predict::TrainConfig::default();
            let eps = [0.1, 0.05, 0.01];
            let rows = match (ngsim, dataset) {
                (Some(ngsim), _) if deploy.is_empty() => {
                    ngsim_study(&ngsim, test.as_deref(), &out, seed, &train, &eps)
                        .map_err(|e| e.to_string())?
                        .0
                }
                (Some(_), _) => return Err("--deploy is for --dataset".into()),
                (None, Some(path)) => {
                    let load = |p: &std::path::Path| {
                        let data = confmerge_predict::Dataset::load(p).map_err(|e| e.to_string())?;
                        data.check_scenario(&scenario, &p.display().to_string())
                            .map_err(|e| e.to_string())?;
                        Ok::<_, String>(data)
                    };
                    let data = load(&path)?;
                    let test_path = test;
                    let test = test_path.as_deref().map(load).transpose()?;
                    let mut deployed = Vec::new();
                    for item in &deploy {
                        let (name, dir) = item
                            .split_once('=')
                            .ok_or(format!("--deploy {item}: expected NAME=DIR"))?;
                        deployed.push((name, load_tools(scenario.clone(), std::path::Path::new(dir), true)?));
                    }
                    let deployed: Vec<(&str, &Toolbox)> = deployed.iter().map(|(n, t)| (*n, t)).collect();
                    let study = RecordingStudy {
                        label: &label,
                        title: &label,
                        seed,
                        by_episode: true,
                        toolbox_files: toolbox,
                        open_loop_table: true,
                        deployed: &deployed,
                    };
                    let inputs: Vec<&std::path::Path> =
                        std::iter::once(path.as_path()).chain(test_path.as_deref()).collect();
                    study.check_files(&inputs, &out).map_err(|e| e.to_string())?;
                    recording_study(&study, data, test, &out, &train, &eps)
                        .map_err(|e| e.to_string())?
                        .0
                }
                (None, None) => unreachable!("clap requires --ngsim or --dataset"),
            };
            println!("| data | predictor | bound | 1-eps | coverage | mean width (s) |\n|---|---|---|---|---|---|");
            for r in rows {
                println!(
                    "| {} | {} | {} | {:.2} | {:.4} | {:.2} |",
                    r.data, r.predictor, r.bound, r.nominal, r.coverage, r.mean_width
                );
            }
        }
        Command::Simulate {
            seed,
            policy,
            params,
            eps,
            model_dir,
            shift,
            out,
            video,
            fps,
            size,
            span,
            show_modes,
            frame,
            frame_at,
        } => {
            let plans = out.as_ref().map(|out| {
                out.with_file_name(format!(
                    "{}_plans.csv",
                    out.file_stem().map_or("episode".into(), |s| s.to_string_lossy())
                ))
            });
            let outputs: Vec<PathBuf> = [&out, &plans, &video, &frame].into_iter().flatten().cloned().collect();
            let inputs: Vec<&std::path::Path> = cli.config.iter().map(|c| c.as_path()).collect();
            confmerge_bench::output::check_outputs_spare_inputs(&inputs, &outputs).map_err(|e| e.to_string())?;
            let tools = load_tools(scenario.clone(), &model_dir, shift)?;
            let mut p = tools
                .policy_with(&policy, Some(eps), &params)
                .map_err(|e| e.to_string())?;
            let options = VideoOptions {
                render: RenderOptions {
                    width: size.0,
                    height: size.1,
                    span,
                    show_modes,
                },
                fps,
            };
            let mut rec = Recording::new(seed);
            let mut still = match &frame {
                Some(_) => Some(FrameGrabber::new(&options.render, frame_at).map_err(|e| e.to_string())?),
                None => None,
            };
            let (row, frames) = confmerge_bench::video::run_recorded(
                &scenario,
                p.as_mut(),
                eps,
                seed,
                out.is_some().then_some(&mut rec),
                video.as_deref().map(|path| (&options, path)),
                still.as_mut(),
            )
            .map_err(|e| e.to_string())?;
            if let (Some(path), Some(image)) = (&frame, still.as_ref().and_then(|s| s.frame())) {
                confmerge_bench::plots::write_rgb_png(path, size.0 as u32, size.1 as u32, image)
                    .map_err(|e| e.to_string())?;
            }
            if let (Some(out), Some(plans)) = (&out, &plans) {
                write_file(out, &rec.to_csv().map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
                write_file(plans, &rec.plans_to_csv().map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
            }
            if let (Some(path), Some(frames)) = (&video, frames) {
                eprintln!("wrote {} ({frames} frames)", path.display());
            }
            println!("{}", serde_json::to_string(&row).expect("serialises"));
        }
        Command::EnvSpeed {
            rounds,
            seconds,
            python,
            peer_script,
        } => {
            let python = python.or_else(|| confmerge_bench::speed::peer_python(std::path::Path::new(".")));
            env_speed(rounds, seconds, python.as_deref(), &peer_script)?
        }
        Command::Sweep {
            policies,
            eps,
            seeds,
            first_seed,
            model_dir,
            shift,
            out,
        } => {
            let tools = load_tools(scenario, &model_dir, shift)?;
            let policies = if policies.is_empty() {
                merge_policy_names().iter().map(|s| s.to_string()).collect()
            } else {
                policies
            };
            let ctx = SummaryContext::from_config(&tools.config);
            let (episodes, timings) =
                sweep_with_bar(&tools, &policies, &eps, first_seed, seeds, &out).map_err(|e| e.to_string())?;
            let (_, markdown) = write_sweep_tables(&out, &episodes, &timings, &ctx, tools.shift.as_deref())
                .map_err(|e| e.to_string())?;
            println!("{markdown}");
        }
        Command::Risk {
            eps,
            episodes,
            seeds,
            first_seed,
            params,
            model_dir,
            out,
        } => {
            let seed_list: Vec<u64> = confmerge_bench::sweep::seed_range(first_seed, seeds as u64)
                .map_err(|e| e.to_string())?
                .collect();
            confmerge_bench::risk::check_test_seeds(&seed_list, episodes).map_err(|e| e.to_string())?;
            let tools = load_tools(scenario, &model_dir, false)?;
            let planner = confmerge_bench::RiskPlanner::with_params(&tools, params).map_err(|e| e.to_string())?;
            let reference = ["conformal", "conformal-gated", "conformal-rss", "oracle"].map(String::from);
            let (mut rows, mut timings) =
                sweep_with_bar(&tools, &reference, &eps, first_seed, seeds, &out).map_err(|e| e.to_string())?;
            let run = confmerge_bench::risk::write_risk_run(
                &tools,
                &planner,
                &eps,
                episodes,
                &seed_list,
                &out,
                &mut rows,
                &mut timings,
            )
            .map_err(|e| e.to_string())?;
            println!("{}\n{}", run.risk_markdown, run.markdown);
        }
    }
    Ok(())
}

fn env_speed(
    rounds: usize,
    seconds: f64,
    python: Option<&std::path::Path>,
    script: &std::path::Path,
) -> Result<(), String> {
    let cmp = confmerge_bench::speed::compare_with_peer(rounds, seconds, python.map(|p| (p, script)))?;
    println!(
        "median confmerge: {:.0} simulated vehicle-seconds/s (inflow, merging episodes, one thread)",
        cmp.our_median()
    );
    if let (Some(theirs), Some(ratio)) = (cmp.their_median(), cmp.ratio()) {
        println!("median highway-env merge-v0: {theirs:.1} vehicle-seconds/s; median ratio of side-by-side rounds {ratio:.0}x");
    }
    Ok(())
}

/// glibc gives each thread that allocates an arena of its own and keeps freed memory there: after
/// the parallel stages of five scenarios `reproduce` peaked at about 240 MB resident, against
/// about 165 MB with the arenas capped at two, one per core of the machines this runs on
/// (measured with `MALLOC_ARENA_MAX`, which this sets unless the environment already does).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn cap_malloc_arenas() {
    extern "C" {
        fn mallopt(param: i32, value: i32) -> i32;
    }
    const M_ARENA_MAX: i32 = -8;
    if std::env::var_os("MALLOC_ARENA_MAX").is_none() {
        #[allow(unsafe_code)]
        // SAFETY: `mallopt` sets an allocator tunable and is called before any other thread
        // exists; a failure (return 0) only leaves the default.
        unsafe {
            mallopt(M_ARENA_MAX, 2);
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn cap_malloc_arenas() {}

fn main() -> ExitCode {
    cap_malloc_arenas();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
