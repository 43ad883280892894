// Jobs that must NOT type-check: .ci/run asserts that `tsc` fails on this file, with an error on
// the line after each `// expect-error` marker below (a misspelt kind; a param of the wrong type).
import type { components } from "./generated/pointd";

type CreateJob = components["schemas"]["CreateJob"];

// expect-error: a misspelt kind
export const misspelt: CreateJob = { type: "downsampel", inputs: { cloud: "cld_1" } };
// expect-error: voxelSize is a number
export const wrongParam: CreateJob = { type: "downsample", inputs: { cloud: "cld_1" }, params: { voxelSize: "0.05" } };
