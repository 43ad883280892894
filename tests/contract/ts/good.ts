// A correct job of every kind (tests/it/contract.rs checks that every `type` in the kind registry
// appears here), written against the types openapi-typescript generates from openapi/openapi.json.
// It must type-check under `tsc --strict`.
import type { components, operations } from "./generated/pointd";

type CreateJob = components["schemas"]["CreateJob"];
type Job = components["schemas"]["JobRecord"];

export const jobs: CreateJob[] = [
  { type: "alphaShape", inputs: { cloud: "cld_1" }, params: { alpha: 0.2 } },
  { type: "changeDetection", inputs: { cloud: "cld_2", reference: "cld_1" }, params: {} },
  { type: "changeSeries", inputs: { epochs: ["cld_1", "cld_2", "cld_3"] } },
  {
    type: "depthToCloud",
    inputs: { depth: "img_1", color: "img_2" },
    params: { fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 },
  },
  { type: "downsample", inputs: { cloud: "cld_1" }, params: { voxelSize: 0.05 }, name: "coarse" },
  { type: "features", inputs: { cloud: "cld_1" } },
  { type: "filter", inputs: { cloud: "cld_1" }, params: { method: "statisticalOutlier", nbNeighbors: 20 } },
  { type: "ground", inputs: { cloud: "cld_1" }, params: {} },
  { type: "normalize", inputs: { cloud: "cld_1" }, params: { mode: "unitScale", fit: "cube" } },
  {
    type: "pipeline",
    inputs: { cloud: "cld_1" },
    params: { steps: [{ type: "downsample", params: { voxelSize: 0.05 } }] },
  },
  {
    type: "register",
    inputs: { cloud: "cld_2", reference: "cld_1" },
    params: {
      estimation: "generalized",
      maxCorrespondence: 0.5,
      initial: [[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    },
  },
  { type: "segment", inputs: { cloud: "cld_1" }, params: { distanceThreshold: 0.01 } },
  { type: "simulate" },
  { type: "stereo", inputs: { left: "img_1", right: "img_2" }, params: { focalLength: 500.0, baseline: 0.1 } },
  {
    type: "transform",
    inputs: { cloud: "cld_1" },
    params: { matrix: [[0, -1, 0, 500000], [1, 0, 0, 5400000], [0, 0, 1, 0], [0, 0, 0, 1]] },
  },
];

// Narrowing on the discriminator gives the kind's own params.
export function voxelOf(job: CreateJob): number | null | undefined {
  return job.type === "downsample" ? job.params?.voxelSize : undefined;
}

// Statuses and kinds of a returned job are enums too.
export function finished(job: Job): boolean {
  const kind: components["schemas"]["JobType"] = job.type;
  return kind.length > 0 && (job.status === "succeeded" || job.status === "failed" || job.status === "canceled");
}

// Operation names are unique, one per route and method.
export type ListJobsQuery = operations["listJobs"]["parameters"]["query"];
export const query: ListJobsQuery = { status: "queued", type: "downsample", limit: 10 };
