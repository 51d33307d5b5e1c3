// Prints Foxglove's published JSON Schemas (npm @foxglove/schemas) for the message types the
// recordings use, so a test can check that the copies in services/recorder/foxglove/ are these.
import { Grid, SceneUpdate } from "@foxglove/schemas/jsonschema.js";

console.log(JSON.stringify({ "foxglove.Grid": Grid, "foxglove.SceneUpdate": SceneUpdate }));
