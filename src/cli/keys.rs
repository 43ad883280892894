//! `pointd keys`: make, list and revoke API keys on the configured database, with no server
//! running (the server sees a change at its next request, since it looks every key up).

use std::path::PathBuf;

use serde_json::json;

use crate::http::keys::check_key_request;
use crate::store::keys::{self, Role};

/// The arguments of `pointd keys`.
#[derive(clap::Args, Debug)]
pub struct KeysArgs {
    /// The service's data directory (its metadata database is DATA_DIR/pointd.db).
    #[arg(long, env = "POINTD_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// Metadata database URL (sqlite:...), when `serve` is given one.
    #[arg(long, env = "POINTD_DATABASE_URL")]
    pub database_url: Option<String>,
    #[command(subcommand)]
    pub command: KeysCommand,
}

/// What to do with keys.
#[derive(clap::Subcommand, Debug)]
pub enum KeysCommand {
    /// Make a key and print it as JSON; `token` is shown this once (only its hash is kept).
    Create {
        /// The tenant it acts for (1-64 of A-Z a-z 0-9 . _ -); data made with `--auth none`
        /// belongs to `default`.
        #[arg(long)]
        tenant: String,
        /// read: list and download. write: also upload, post jobs, cancel, delete. admin: also
        /// manage keys.
        #[arg(long, value_parser = ["read", "write", "admin"])]
        role: String,
        /// A label, e.g. who holds it.
        #[arg(long)]
        name: Option<String>,
    },
    /// Print every key (never a token) as a JSON array.
    List {
        /// Only this tenant's.
        #[arg(long)]
        tenant: Option<String>,
    },
    /// Revoke a key at once; prints it.
    Revoke {
        /// The key's id (`key_…`).
        id: String,
    },
}

/// Runs the command; the error is a line for stderr.
pub fn run(args: &KeysArgs) -> Result<(), String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the runtime: {e}"))?;
    rt.block_on(async {
        let db = crate::store::open_meta(&args.data_dir, args.database_url.as_deref())
            .await
            .map_err(|e| e.to_string())?;
        let out = match &args.command {
            KeysCommand::Create { tenant, role, name } => {
                check_key_request(tenant, name.as_deref()).map_err(|e| e.message)?;
                let role = Role::parse(role).ok_or_else(|| format!("unknown role {role}"))?;
                let (key, token) = keys::create(&db, tenant, role, name.as_deref())
                    .await
                    .map_err(|e| e.to_string())?;
                let mut v = json!(key);
                v["token"] = json!(token);
                v
            }
            KeysCommand::List { tenant } => json!(
                keys::list(&db, tenant.as_deref())
                    .await
                    .map_err(|e| e.to_string())?
            ),
            KeysCommand::Revoke { id } => {
                json!(keys::revoke(&db, id).await.map_err(|e| e.to_string())?)
            }
        };
        db.close().await;
        println!(
            "{}",
            serde_json::to_string_pretty(&out).map_err(|e| e.to_string())?
        );
        Ok(())
    })
}
