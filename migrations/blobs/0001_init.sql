-- blob database: payload bytes in chunks, kept apart from metadata so big writes never block status updates.
create table blob (
    id         text primary key,
    state      text not null check (state in ('partial','complete')),
    size_bytes integer not null default 0,
    sha256     text,
    created_at text not null
);

create table blob_chunk (
    blob_id text not null references blob(id) on delete cascade,
    seq     integer not null,
    data    blob not null,
    primary key (blob_id, seq)
) without rowid;
