//! `descrl-sim`: look at and measure the embedded simulator from the command line.
//!
//! Subcommands: `tour` (a house, an oracle SAVNav episode, its map and metrics),
//! `map` (a house's picture), `episodes` (build an episode set), `speaker` (write a
//! speaker dataset), `bench` (stepping throughput, `--json`), `serve` (the envs as a
//! `descrl.v1.Simulator` gRPC service).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use rand::{Rng, SeedableRng};
use serde::Deserialize;

use descrl_sim::audio::{self, SceneAudio, SoundSource};
use descrl_sim::cartpole::CartPoleConfig;
use descrl_sim::category::Category;
use descrl_sim::env::{NavEnv, ObsConfig};
use descrl_sim::episode::{generate_episode, EpisodeSet, EpisodeSetSpec};
use descrl_sim::graph::Action;
use descrl_sim::graph::AgentState;
use descrl_sim::house::HouseConfig;
use descrl_sim::metrics::{AggregateMetrics, EpisodeMetrics};
use descrl_sim::render::{self, Renderer, View};
use descrl_sim::rng::SimRng;
use descrl_sim::scene::{Scene, ScenePool};
use descrl_sim::sensors::SensorConfig;
use descrl_sim::sound::SoundSplit;
use descrl_sim::speaker::{self, SpeakerConfig};
use descrl_sim::split::Split;
use descrl_sim::task::{TaskConfig, TaskKind};
use descrl_sim::vec_env::{VecEnv, VecEnvConfig};
use descrl_viz::map::{render_map, MapOverlay, MapStyle};

#[derive(Parser)]
#[command(
    name = "descrl-sim",
    version,
    about = "The embedded navigation simulator of DescRL: houses, tasks, oracle, metrics, maps.",
    long_about = "The embedded navigation simulator of DescRL.\n\n\
        Procedural houses with typed rooms and the 21 SoundSpaces object categories, a \
        1 m navigation grid with 4 headings, the SAVNav / AudioNav / ObjNav / VLN tasks and \
        CartPole-v1, the shortest-path oracle, and the SR / SPL / SNA / DTG / SWS / NE metrics.\n\n\
        Start with `descrl-sim tour`: it builds a house, runs the oracle on a SAVNav episode, \
        writes the top-down map and prints the episode's metrics."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate a house, run the oracle (and a noisy oracle) on a SAVNav episode, write
    /// the top-down maps and the episode log, print the metrics.
    Tour(TourArgs),
    /// Write the top-down map picture of a house.
    Map(MapArgs),
    /// Build a reproducible episode set (JSON) for a task and split.
    Episodes(EpisodesArgs),
    /// Write a speaker dataset (shortest paths with R2R-style instructions) as JSONL.
    Speaker(SpeakerArgs),
    /// Write what the agent sees and hears at a state: rgb.png, depth.png,
    /// semantic.png, spectrogram.png and hearing.wav.
    View(ViewArgs),
    /// Measure stepping throughput (graph + task, and the sensors asked for).
    Bench(BenchArgs),
    /// Serve a vector env as the `descrl.v1.Simulator` gRPC service (batched reset and
    /// step), for actors with `env.backend = "remote"` and for other languages.
    Serve(ServeArgs),
}

#[derive(Args)]
struct ServeArgs {
    /// A run config (TOML): its `[env]` table says what to serve (task, house, scenes,
    /// sensors, task settings), so the server and the learner read one file.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The task, replacing the config's: cartpole, savnav, audionav, objnav, vln.
    #[arg(long)]
    task: Option<String>,
    /// Envs stepped per call (N).
    #[arg(long, default_value_t = 8)]
    num_envs: usize,
    /// Worker threads that step the envs.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Seed of the envs' random streams (a Reset with a seed replaces it).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Scenes from this split: train, val, test.
    #[arg(long, default_value = "train")]
    split: String,
    /// Serve the privileged training-only fields (point goal, oracle action, ...):
    /// off without `--config`; with it, `[env.obs] privileged` decides unless this
    /// flag turns them on.
    #[arg(long)]
    privileged: bool,
    /// Leave finished envs ended until a Reset names them (default: they restart
    /// inside Step, as the actors' vector env does).
    #[arg(long)]
    no_auto_reset: bool,
    /// Address to listen on. Without --tls-cert only a loopback address is served
    /// (or any with --allow-plaintext).
    #[arg(long, default_value = "127.0.0.1:50071")]
    addr: std::net::SocketAddr,
    #[command(flatten)]
    security: descrl_security::SecurityArgs,
    /// Serve Prometheus metrics (`descrl_sim_requests_total`,
    /// `descrl_sim_refused_total`) on this address.
    #[arg(long)]
    metrics_addr: Option<std::net::SocketAddr>,
}

/// House and task settings shared by the subcommands.
#[derive(Args, Clone)]
struct WorldArgs {
    /// House size preset: tiny (~40 nodes), small, medium, large (~400 nodes).
    #[arg(long, default_value = "medium")]
    size: String,
    /// A TOML file with `[house]` and `[task]` tables (fields of HouseConfig and
    /// TaskConfig); its values replace the preset's.
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct WorldFile {
    house: Option<HouseConfig>,
    task: Option<TaskConfig>,
}

impl WorldArgs {
    fn load(&self) -> Result<(HouseConfig, TaskConfig)> {
        let mut house = HouseConfig::preset(&self.size)?;
        let mut task = TaskConfig::default();
        if let Some(path) = &self.config {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading config {}", path.display()))?;
            let file: WorldFile = toml::from_str(&text)
                .with_context(|| format!("config {} is not valid", path.display()))?;
            if let Some(h) = file.house {
                house = h;
            }
            if let Some(t) = file.task {
                task = t;
            }
        }
        house
            .validate()
            .with_context(|| format!("house settings (--size {})", self.size))?;
        task.validate().context("task settings")?;
        Ok((house, task))
    }
}

#[derive(Args)]
struct TourArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// Scene seed (train split seeds are 0-7 mod 10).
    #[arg(long, default_value_t = 0)]
    scene: u64,
    /// Episode seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Task of the tour episode.
    #[arg(long, default_value = "savnav")]
    task: String,
    /// Output directory (maps and the episode log).
    #[arg(long, default_value = "runs/tour")]
    out: PathBuf,
}

#[derive(Args)]
struct MapArgs {
    #[command(flatten)]
    world: WorldArgs,
    #[arg(long, default_value_t = 0)]
    scene: u64,
    /// Pixels per metre.
    #[arg(long, default_value_t = 40)]
    scale: u32,
    #[arg(long, default_value = "map.png")]
    out: PathBuf,
}

#[derive(Args)]
struct EpisodesArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// savnav, audionav, objnav or vln.
    #[arg(long, default_value = "savnav")]
    task: String,
    /// train, val or test.
    #[arg(long, default_value = "train")]
    split: String,
    /// Scenes of the split to use.
    #[arg(long, default_value_t = 10)]
    scenes: usize,
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// heard or unheard clips (default: heard for train, unheard otherwise).
    #[arg(long)]
    sounds: Option<String>,
    #[arg(long, default_value = "episodes.json")]
    out: PathBuf,
}

#[derive(Args)]
struct SpeakerArgs {
    #[command(flatten)]
    world: WorldArgs,
    #[arg(long, default_value = "train")]
    split: String,
    #[arg(long, default_value_t = 20)]
    scenes: usize,
    #[arg(long, default_value_t = 1000)]
    samples: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value = "speaker.jsonl")]
    out: PathBuf,
}

#[derive(Args)]
struct ViewArgs {
    #[command(flatten)]
    world: WorldArgs,
    #[arg(long, default_value_t = 0)]
    scene: u64,
    /// Navigation node the agent stands on (0..nodes).
    #[arg(long, default_value_t = 0)]
    node: u32,
    /// Heading: 0 north, 1 east, 2 south, 3 west.
    #[arg(long, default_value_t = 0)]
    heading: u8,
    /// Image resolution (pixels a side).
    #[arg(long, default_value_t = 128)]
    res: u32,
    /// Category of the sounding object (default: the scene's first object).
    #[arg(long)]
    category: Option<String>,
    /// Clip of the category (0..6; 0..4 are heard, 4..6 unheard).
    #[arg(long, default_value_t = 0)]
    clip: u32,
    /// Episode step whose second of sound to play.
    #[arg(long, default_value_t = 0)]
    t: u32,
    #[arg(long, default_value = "runs/view")]
    out: PathBuf,
}

#[derive(Args)]
struct BenchArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// savnav, audionav, objnav, vln or cartpole.
    #[arg(long, default_value = "savnav")]
    task: String,
    #[arg(long, default_value_t = 256)]
    envs: usize,
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Scenes of the split the envs draw episodes from (each has its own view cache).
    #[arg(long, default_value_t = VecEnvConfig::default().num_scenes)]
    scenes: usize,
    /// Batched steps to time (each steps every env once).
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Chance of STOP in the random policy (the rest is uniform over move and turns).
    #[arg(long, default_value_t = 0.01)]
    p_stop: f64,
    /// Sensors to produce: a comma-separated list of rgb, depth, semantic,
    /// spectrogram (default: none, graph + task only).
    #[arg(long, default_value = "none")]
    sensors: String,
    /// Camera resolution when a camera sensor is on.
    #[arg(long, default_value_t = 128)]
    res: u32,
    /// Print one JSON line instead of text.
    #[arg(long)]
    json: bool,
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Tour(a) => tour(a),
        Command::Map(a) => map(a),
        Command::Episodes(a) => episodes(a),
        Command::Speaker(a) => speaker_cmd(a),
        Command::View(a) => view(a),
        Command::Bench(a) => bench(a),
        Command::Serve(a) => serve(a),
    }
}

fn serve(a: ServeArgs) -> Result<()> {
    use descrl_simserver::server::{self, EnvTable, ServeLimits, SimService};
    let mut table = match &a.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading config {}", path.display()))?;
            EnvTable::from_run_config(&text)
                .map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?
        }
        // Without a run config the privileged fields are served only when asked.
        None => {
            let mut t = EnvTable::default();
            t.obs.privileged = false;
            t
        }
    };
    if let Some(t) = &a.task {
        table.task = TaskKind::from_name(t)?;
    }
    if a.privileged {
        table.obs.privileged = true;
    }
    let split = Split::from_name(&a.split)?;
    let env = table
        .vec_env(a.num_envs, a.threads, a.seed, split, !a.no_auto_reset)
        .context("building the envs")?;
    let service = SimService::new(env, ServeLimits::default());
    let spec = service.spec().clone();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Some(m) = a.metrics_addr {
        metrics_exporter_prometheus::PrometheusBuilder::new()
            .with_http_listener(m)
            .install()
            .context("starting the metrics endpoint")?;
    }
    let security = descrl_security::Security::from_args(&a.security)?;
    security.check_bind("descrl-sim serve", a.addr)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(a.addr)
            .await
            .with_context(|| format!("binding {}", a.addr))?;
        let bound = listener.local_addr()?;
        // The line scripts and tests wait for.
        println!(
            "descrl-sim serve: listening on {bound}: task {}, {} envs, {} actions, auto-reset {}",
            spec.task, spec.num_envs, spec.num_actions, spec.auto_reset
        );
        use std::io::Write;
        std::io::stdout().flush().ok();
        let shutdown = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        let term = async {
            #[cfg(unix)]
            {
                if let Ok(mut s) =
                    tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                {
                    s.recv().await;
                }
            }
        };
        let stop = async {
            tokio::select! {
                _ = shutdown => {},
                _ = term => {},
            }
            tracing::info!("stopping");
        };
        server::serve(service, listener, &security, stop)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok::<_, anyhow::Error>(())
    })
}

fn print_metrics(label: &str, m: &EpisodeMetrics) {
    println!(
        "{label:<14} SR {:.2}  SPL {:.3}  SNA {:.3}  DTG {:>5.2} m  SWS {:.2}  NE {:>5.2} m  steps {:>3}  path {:>5.1} m  return {:>7.3}",
        m.success, m.spl, m.sna, m.dtg, m.sws, m.ne, m.steps, m.path_length, m.episode_return
    );
}

fn tour(a: TourArgs) -> Result<()> {
    let (house, task_config) = a.world.load()?;
    let task = TaskKind::from_name(&a.task)?;
    if !task.is_navigation() {
        bail!("the tour runs a navigation task: savnav, audionav, objnav or vln");
    }
    let scene = Arc::new(Scene::generate(&house, a.scene)?);
    let mut rng = SimRng::seed_from_u64(a.seed);
    let episode = generate_episode(&scene, task, &task_config, SoundSplit::Heard, 0, &mut rng)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let rooms = scene.house.rooms.len();
    println!(
        "scene {} ({} split): {} rooms, {} objects, {} navigable nodes, {:.0} x {:.0} m",
        scene.seed,
        Split::of_seed(scene.seed),
        rooms,
        scene.house.objects.len(),
        scene.graph.len(),
        scene.house.size_m()[0],
        scene.house.size_m()[1]
    );
    let goal = episode
        .goal_category
        .map(|c| c.words())
        .unwrap_or_else(|| "the end of the instructed path".to_string());
    println!(
        "{} episode: find the {goal}; start {:.0} m away (geodesic), shortest action sequence {} actions{}",
        task,
        episode.geodesic,
        episode.optimal_actions,
        episode
            .sound
            .as_ref()
            .and_then(|s| s.duration)
            .map(|d| format!(", sound plays {d} steps"))
            .unwrap_or_default()
    );
    let config = Arc::new(task_config);
    let log_path = a.out.join("episodes.jsonl");
    let mut log = String::new();
    let mut all = Vec::new();
    // The oracle, then a noisy oracle that takes a random action 30% of the time.
    for (label, noise) in [("oracle", 0.0), ("noisy oracle", 0.3)] {
        let mut env = NavEnv::new(scene.clone(), config.clone(), episode.clone())?;
        let mut noise_rng = SimRng::seed_from_u64(a.seed ^ 0x5eed);
        while !env.is_done() {
            let action = if noise_rng.random::<f64>() < noise {
                Action::ALL[noise_rng.random_range(1..4)]
            } else {
                env.oracle_action()
            };
            env.step(action, 0)?;
        }
        let report = env.report();
        print_metrics(label, &report.metrics);
        let file = a.out.join(format!("tour-{}.png", label.replace(' ', "-")));
        let m = &report.metrics;
        let overlay = MapOverlay {
            title: format!(
                "scene {} - {} - find the {goal} - {label}",
                scene.seed,
                task.name().to_uppercase()
            ),
            start: Some(episode.start),
            path: report.path.clone(),
            goal_view_points: episode.goal_nodes.clone(),
            goal_objects: episode.goal_objects.clone(),
            distractor_objects: Vec::new(),
            caption: vec![format!(
                "SR {:.0}  SPL {:.2}  SNA {:.2}  DTG {:.1} m  SWS {:.0}  steps {}  path {:.0} m",
                m.success, m.spl, m.sna, m.dtg, m.sws, m.steps, m.path_length
            )],
        };
        render_map(&scene, &overlay, &MapStyle::default()).write_png(&file)?;
        println!("               map: {}", file.display());
        log.push_str(&serde_json::to_string(&report)?);
        log.push('\n');
        all.push(report.metrics);
    }
    std::fs::write(&log_path, log).with_context(|| format!("writing {}", log_path.display()))?;
    let agg = AggregateMetrics::of(&all);
    println!(
        "mean over {} episodes: SR {:.2}  SPL {:.3}  SNA {:.3}  DTG {:.2} m",
        agg.episodes, agg.sr, agg.spl, agg.sna, agg.dtg
    );
    println!("episode log: {}", log_path.display());
    Ok(())
}

fn map(a: MapArgs) -> Result<()> {
    let (house, _) = a.world.load()?;
    let scene = Scene::generate(&house, a.scene)?;
    let style = MapStyle {
        pixels_per_metre: a.scale.clamp(8, 200),
        ..MapStyle::default()
    };
    let overlay = MapOverlay {
        title: format!(
            "scene {} ({} split)",
            scene.seed,
            Split::of_seed(scene.seed)
        ),
        ..MapOverlay::default()
    };
    render_map(&scene, &overlay, &style).write_png(&a.out)?;
    println!(
        "{}: {} rooms, {} objects, {} nodes",
        a.out.display(),
        scene.house.rooms.len(),
        scene.house.objects.len(),
        scene.graph.len()
    );
    Ok(())
}

fn episodes(a: EpisodesArgs) -> Result<()> {
    let (house, task_config) = a.world.load()?;
    let task = TaskKind::from_name(&a.task)?;
    if !task.is_navigation() {
        bail!("episode sets are for navigation tasks: savnav, audionav, objnav, vln");
    }
    let pool = ScenePool::new(house)?;
    let spec = EpisodeSetSpec {
        task,
        split: Split::from_name(&a.split)?,
        sounds: a.sounds.as_deref().map(SoundSplit::from_name).transpose()?,
        num_scenes: a.scenes,
        num_episodes: a.episodes,
        seed: a.seed,
    };
    let set = EpisodeSet::build(&pool, &task_config, &spec)?;
    set.save(&a.out)?;
    let mean_geo =
        set.episodes.iter().map(|e| e.geodesic).sum::<f32>() / set.episodes.len().max(1) as f32;
    println!(
        "{}: {} {} episodes ({} split, {:?} sounds) over {} scenes, mean geodesic {:.1} m",
        a.out.display(),
        set.episodes.len(),
        task,
        set.split,
        set.sounds,
        set.num_scenes,
        mean_geo
    );
    Ok(())
}

fn speaker_cmd(a: SpeakerArgs) -> Result<()> {
    let (house, _) = a.world.load()?;
    let split = Split::from_name(&a.split)?;
    let pool = ScenePool::new(house)?;
    let samples = speaker::generate(
        &pool,
        &split.scene_seeds(a.scenes),
        &SpeakerConfig::default(),
        a.samples,
        a.seed,
    )?;
    speaker::write_jsonl(&samples, &a.out)?;
    println!("{}: {} samples", a.out.display(), samples.len());
    for s in samples.iter().take(3) {
        println!("  - {}", s.instruction);
    }
    Ok(())
}

fn view(a: ViewArgs) -> Result<()> {
    let (house, task_config) = a.world.load()?;
    let scene = Scene::generate(&house, a.scene)?;
    let n = scene.graph.len() as u32;
    if a.node >= n {
        bail!(
            "--node {} is not a node of scene {}: nodes are 0..{n}",
            a.node,
            scene.seed
        );
    }
    if a.heading > 3 {
        bail!(
            "--heading {} is not a heading: 0 north, 1 east, 2 south, 3 west",
            a.heading
        );
    }
    let state = AgentState {
        node: a.node,
        heading: a.heading,
    };
    let camera = render::CameraConfig {
        resolution: a.res,
        ..Default::default()
    };
    let renderer = Renderer::new(&scene.house, &camera)?;
    let mut frame = View::new(&camera);
    renderer.render_state(&scene.graph, state, frame.as_mut())?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    descrl_viz::rgb_image(a.res, &frame.rgb)?.write_png(&a.out.join("rgb.png"))?;
    descrl_viz::depth_image(a.res, &frame.depth, camera.max_depth)?
        .write_png(&a.out.join("depth.png"))?;
    descrl_viz::semantic_image(a.res, &frame.semantic)?.write_png(&a.out.join("semantic.png"))?;
    let object = match &a.category {
        Some(name) => {
            let c = Category::from_name(name)?;
            scene
                .house
                .objects_of(c)
                .next()
                .with_context(|| format!("scene {} has no {name}", scene.seed))?
        }
        None => scene
            .house
            .objects
            .first()
            .with_context(|| format!("scene {} has no objects to play a sound", scene.seed))?,
    };
    let vps = scene.view_points(object, task_config.success_distance);
    let source_node = scene
        .source_node(object, &vps)
        .with_context(|| format!("object {} has no view point to sound from", object.id))?;
    let sources = [SoundSource {
        node: source_node,
        category: object.category,
        clip: a.clip,
        gain: 1.0,
    }];
    let hearing = SceneAudio::new(&scene, &audio::AudioConfig::default())?;
    let mut spec = vec![0.0; audio::SPEC_LEN];
    hearing.spectrogram(&scene, state, &sources, a.t, false, &mut spec)?;
    descrl_viz::spectrogram_image(&spec)?.write_png(&a.out.join("spectrogram.png"))?;
    let mut wave = [Vec::new(), Vec::new()];
    hearing.binaural(&scene, state, &sources, a.t, &mut wave)?;
    audio::write_wav(&a.out.join("hearing.wav"), &wave)?;
    let rms = |w: &[f32]| (w.iter().map(|x| x * x).sum::<f32>() / w.len().max(1) as f32).sqrt();
    let room = scene
        .house
        .room_of_cell(scene.graph.cell(a.node).0, scene.graph.cell(a.node).1);
    println!(
        "scene {} node {} heading {} ({} #{}): wrote rgb.png, depth.png, semantic.png, spectrogram.png, hearing.wav to {}",
        scene.seed,
        a.node,
        a.heading,
        room.kind,
        room.id,
        a.out.display()
    );
    println!(
        "sound: {} clip {} from node {} ({:.1} m away, geodesic); RMS left {:.4}, right {:.4}",
        object.category,
        a.clip,
        source_node,
        scene.distances(&[source_node]).geodesic(a.node),
        rms(&wave[0]),
        rms(&wave[1])
    );
    Ok(())
}

fn rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string(Path::new("/proc/self/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn bench(a: BenchArgs) -> Result<()> {
    let (house, task_config) = a.world.load()?;
    let task = TaskKind::from_name(&a.task)?;
    if !(0.0..=1.0).contains(&a.p_stop) {
        bail!("--p-stop {} must be in [0, 1]", a.p_stop);
    }
    let mut sensors = SensorConfig::from_list(&a.sensors)?;
    sensors.camera.resolution = a.res;
    let config = VecEnvConfig {
        task,
        num_envs: a.envs,
        threads: a.threads,
        num_scenes: a.scenes,
        obs: ObsConfig {
            sensors: sensors.clone(),
            ..ObsConfig::default()
        },
        ..VecEnvConfig::default()
    };
    let mut envs = VecEnv::new(config, house, task_config, CartPoleConfig::default())?;
    let n = envs.num_envs();
    let num_actions = envs.num_actions() as i64;
    let mut rng = SimRng::seed_from_u64(7);
    let draw = |rng: &mut SimRng| -> i64 {
        if task == TaskKind::CartPole {
            rng.random_range(0..num_actions)
        } else if rng.random::<f64>() < a.p_stop {
            0
        } else {
            rng.random_range(1..num_actions)
        }
    };
    // Actions are drawn before timing, so the clock sees only the simulator.
    let warmup = (a.steps / 10).max(1);
    let plan: Vec<i64> = (0..(a.steps + warmup) * n)
        .map(|_| draw(&mut rng))
        .collect();
    let mut episodes = 0usize;
    for chunk in plan[..warmup * n].chunks(n) {
        envs.step(chunk)?;
    }
    let start = Instant::now();
    for chunk in plan[warmup * n..].chunks(n) {
        let batch = envs.step(chunk)?;
        episodes += batch.reports.iter().filter(|r| r.is_some()).count();
    }
    let secs = start.elapsed().as_secs_f64();
    let steps = (a.steps * n) as f64;
    let sps = steps / secs;
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "task": task.name(),
                "envs": n,
                "threads": a.threads,
                "size": a.world.size,
                "scenes": a.scenes,
                "sensors": sensors.names(),
                "res": a.res,
                "sensor_cache_bytes": envs.sensors().cache_bytes(),
                "view_cache_hits_misses": envs.sensors().view_cache_stats(),
                "audio_caches": envs.sensors().audio_cache_stats(),
                "steps": steps as u64,
                "episodes": episodes,
                "seconds": secs,
                "steps_per_sec": sps,
                "p_stop": a.p_stop,
                "rss_bytes": rss_bytes(),
            })
        );
    } else {
        println!(
            "{task} [{}]: {n} envs, {} threads: {:.0} steps/s ({} steps, {episodes} episodes ended, {:.2} s, RSS {} MiB)",
            sensors.names().join(","),
            a.threads,
            sps,
            steps as u64,
            secs,
            rss_bytes().unwrap_or(0) >> 20
        );
    }
    Ok(())
}
