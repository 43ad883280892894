-- tenants and api keys (#14): every cloud, image and job belongs to the tenant whose key made it.
-- Rows made before keys existed, and everything made with --auth none, belong to 'default', so a
-- key created with --tenant default sees them after a switch to --auth keys.
alter table cloud add column tenant text not null default 'default';
alter table image add column tenant text not null default 'default';
alter table job add column tenant text not null default 'default';
create index cloud_tenant on cloud(tenant, id);
create index image_tenant on image(tenant, id);
create index job_tenant on job(tenant, id);

-- only the sha256 of a key is kept; the key itself is shown once, when it is made.
create table api_key (
    id         text primary key,
    tenant     text not null,
    role       text not null check (role in ('admin', 'write', 'read')),
    name       text,
    hash       text not null unique,
    created_at text not null,
    revoked_at text
);
