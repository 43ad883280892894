//! The `api_key` table: keys are random 256-bit tokens, kept only as their SHA-256, each with a
//! tenant and a role.

use rand::RngCore;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sqlx::SqlitePool;
use utoipa::ToSchema;

use super::{StoreError, new_id, now_rfc3339};

/// What a key may do. `read` lists and downloads; `write` also uploads, posts, cancels and
/// deletes; `admin` also manages keys (of every tenant) and sees the service's storage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Read,
    Write,
    Admin,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Read => "read",
            Role::Write => "write",
            Role::Admin => "admin",
        }
    }

    pub fn parse(s: &str) -> Option<Role> {
        Some(match s {
            "read" => Role::Read,
            "write" => Role::Write,
            "admin" => Role::Admin,
            _ => return None,
        })
    }
}

/// A key as listed: never the token itself.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub struct KeyRecord {
    pub id: String,
    pub tenant: String,
    pub role: Role,
    pub name: Option<String>,
    pub created_at: String,
    /// Null while the key works.
    pub revoked_at: Option<String>,
}

/// The tenant that `--auth none` serves, and that rows made before keys existed belong to.
pub const DEFAULT_TENANT: &str = "default";

/// Prefix of every token, so that a leaked one is recognisable (secret scanners match on it).
pub const TOKEN_PREFIX: &str = "pointd_";

/// A tenant name: 1–64 of `[A-Za-z0-9._-]`, so it is safe in logs, paths and object keys.
pub fn valid_tenant(t: &str) -> bool {
    (1..=64).contains(&t.len())
        && t.bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
}

fn hash(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

#[derive(sqlx::FromRow)]
struct Row {
    id: String,
    tenant: String,
    role: String,
    name: Option<String>,
    created_at: String,
    revoked_at: Option<String>,
}

impl Row {
    fn into_record(self) -> Result<KeyRecord, StoreError> {
        Ok(KeyRecord {
            role: Role::parse(&self.role)
                .ok_or_else(|| StoreError::Corrupt(format!("key role {}", self.role)))?,
            id: self.id,
            tenant: self.tenant,
            name: self.name,
            created_at: self.created_at,
            revoked_at: self.revoked_at,
        })
    }
}

const COLUMNS: &str = "id, tenant, role, name, created_at, revoked_at";

/// Makes a key and returns it with its token, which is not stored and cannot be shown again.
pub async fn create(
    db: &SqlitePool,
    tenant: &str,
    role: Role,
    name: Option<&str>,
) -> Result<(KeyRecord, String), StoreError> {
    let mut secret = [0u8; 32];
    // ThreadRng is a CSPRNG seeded from the OS, fit for key material.
    rand::rng().fill_bytes(&mut secret);
    let token = format!("{TOKEN_PREFIX}{}", hex::encode(secret));
    let rec = KeyRecord {
        id: new_id("key"),
        tenant: tenant.to_string(),
        role,
        name: name.map(str::to_string),
        created_at: now_rfc3339(),
        revoked_at: None,
    };
    sqlx::query(
        "insert into api_key (id, tenant, role, name, hash, created_at) values (?, ?, ?, ?, ?, ?)",
    )
    .bind(&rec.id)
    .bind(&rec.tenant)
    .bind(role.as_str())
    .bind(&rec.name)
    .bind(hash(&token))
    .bind(&rec.created_at)
    .execute(db)
    .await?;
    Ok((rec, token))
}

/// The working key whose token this is, if any. Revoked keys do not authenticate.
pub async fn authenticate(db: &SqlitePool, token: &str) -> Result<Option<KeyRecord>, StoreError> {
    let sql = format!("select {COLUMNS} from api_key where hash = ? and revoked_at is null");
    let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(hash(token))
        .fetch_optional(db)
        .await?;
    row.map(Row::into_record).transpose()
}

/// Every key, revoked ones included, in creation order; only of `tenant` when given.
pub async fn list(db: &SqlitePool, tenant: Option<&str>) -> Result<Vec<KeyRecord>, StoreError> {
    let sql =
        format!("select {COLUMNS} from api_key where (?1 is null or tenant = ?1) order by id");
    let rows: Vec<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(tenant)
        .fetch_all(db)
        .await?;
    rows.into_iter().map(Row::into_record).collect()
}

/// Revokes a key (at once: every request looks its key up). Revoking a revoked key changes
/// nothing and answers it as it is.
pub async fn revoke(db: &SqlitePool, id: &str) -> Result<KeyRecord, StoreError> {
    sqlx::query("update api_key set revoked_at = ? where id = ? and revoked_at is null")
        .bind(now_rfc3339())
        .bind(id)
        .execute(db)
        .await?;
    let sql = format!("select {COLUMNS} from api_key where id = ?");
    let row: Option<Row> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(db)
        .await?;
    row.ok_or_else(|| StoreError::not_found("key", id))?
        .into_record()
}
