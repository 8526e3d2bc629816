// node scripts/gltf_validate.js FILE.glb: the Khronos glTF-Validator report of FILE as JSON on
// stdout (the validator installed by `scripts/setup.sh test` under .venv/gltf-validator).
const fs = require("fs");
const validator = require(process.env.GLTF_VALIDATOR || "gltf-validator");
const data = new Uint8Array(fs.readFileSync(process.argv[2]));
validator.validateBytes(data, { maxIssues: 100 }).then(
  (report) => console.log(JSON.stringify(report)),
  (error) => { console.error(String(error)); process.exit(1); }
);
