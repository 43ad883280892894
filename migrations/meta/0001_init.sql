-- metadata database: clouds, jobs and which clouds each job reads.
create table cloud (
    id          text primary key,
    name        text not null,
    format      text not null,
    point_count integer not null,
    nan_count   integer not null,
    bounds      text,            -- json {"min":[x,y,z],"max":[x,y,z]} or null when no finite point
    fields      text not null,   -- json [{"name","type"}]
    size_bytes  integer not null,
    sha256      text not null,
    blob_id     text not null,
    source_job  text references job(id) on delete set null,
    created_at  text not null
);
create index cloud_created on cloud(created_at, id);
create index cloud_source_job on cloud(source_job);

create table job (
    id           text primary key,
    type         text not null,
    name         text,
    status       text not null check (status in ('queued','running','succeeded','failed','canceled')),
    params       text not null,  -- json, normalised with defaults
    inputs       text not null,  -- json {"cloud":..,"reference":..,"epochs":[..]}
    progress     real not null default 0,
    stage        text not null default '',
    result       text,           -- json {"summary","clouds","artifacts"}
    error        text,           -- json {"code","message","details"}
    cancel_requested integer not null default 0,
    attempts     integer not null default 0,
    created_at   text not null,
    started_at   text,
    finished_at  text
);
create index job_status_created on job(status, created_at, id);
create index job_created on job(created_at, id);

create table job_input (
    job_id   text not null references job(id) on delete cascade,
    cloud_id text not null,
    role     text not null,
    primary key (job_id, cloud_id, role)
);
create index job_input_cloud on job_input(cloud_id);

create table artifact (
    job_id     text not null references job(id) on delete cascade,
    name       text not null,
    media_type text not null,
    size_bytes integer not null,
    sha256     text not null,
    blob_id    text not null,
    primary key (job_id, name)
);
