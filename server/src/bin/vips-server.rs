//! `vips-server`: the pose-space gRPC service.

use clap::Parser;
use server::config::Config;

fn main() -> std::process::ExitCode {
    let config = Config::parse();
    pin_compute_threads();
    match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt.block_on(serve(config)),
        Err(e) => {
            eprintln!("vips-server: cannot start the async runtime: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// candle resolves its compute thread count on every matrix product and, when
/// `RAYON_NUM_THREADS` is unset, re-reads /proc/cpuinfo each time: ~10 % of a guided
/// ProjectEdit step in a profile. Resolve it once, before any other thread exists.
fn pin_compute_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = models::net::compute_threads();
        // SAFETY: called at the top of main, before the runtime or any other thread starts.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", n.to_string()) };
    }
}

async fn serve(config: Config) -> std::process::ExitCode {
    server::logging::init(config.log_format);
    let handle = match server::run::start(config).await {
        Ok(h) => h,
        Err(e) => {
            tracing::error!(error = %e, "vips-server failed to start");
            return std::process::ExitCode::FAILURE;
        }
    };
    match handle.run_until(shutdown_signal()).await {
        Ok(()) => {
            tracing::info!("vips-server stopped");
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!(error = %e, "vips-server failed");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Resolves on ctrl-c or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::warn!(error = %e, "ctrl-c handler unavailable");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!(error = %e, "SIGTERM handler unavailable");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("ctrl-c received"),
        _ = term => tracing::info!("SIGTERM received"),
    }
}
