// Validate glTF files with the Khronos glTF-Validator; prints one JSON report per file
// ({"file", "numErrors", "numWarnings", "messages"}) as a JSON array. Exit 1 if any has errors.
// Usage: node .ci/node/validate.mjs FILE.glb [...]
import { readFile } from "node:fs/promises";
import validator from "gltf-validator";

const reports = [];
let failed = false;
for (const file of process.argv.slice(2)) {
  const report = await validator.validateBytes(new Uint8Array(await readFile(file)), { maxIssues: 200 });
  const issues = report.issues;
  reports.push({ file, numErrors: issues.numErrors, numWarnings: issues.numWarnings, messages: issues.messages });
  failed ||= issues.numErrors > 0;
}
console.log(JSON.stringify(reports, null, 1));
process.exit(failed ? 1 : 0);
