-- uploaded images (depth maps, colour images, stereo views); jobs reference them through job_input
-- with an image role (depth, color, left, right).
create table image (
    id          text primary key,
    name        text not null,
    format      text not null,   -- png, tiff, pfm
    width       integer not null,
    height      integer not null,
    channels    integer not null,
    bit_depth   integer not null, -- 8, 16, or 32 (float)
    size_bytes  integer not null,
    sha256      text not null,
    blob_id     text not null,
    created_at  text not null
);
create index image_created on image(created_at, id);
