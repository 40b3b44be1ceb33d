// deploy/validate.sh: validates the custom resources of the rendered manifests (a JSON list
// written by check_stack.py extract-crds) against KEDA's CRD schemas, as generated into
// validators by the npm package @kubernetes-models/keda. Exit 1 on the first invalid object.
import { readFileSync } from "node:fs";
import { ScaledObject } from "@kubernetes-models/keda/keda.sh/v1alpha1/ScaledObject";

const models = { "keda.sh/v1alpha1/ScaledObject": ScaledObject };
const docs = JSON.parse(readFileSync(process.argv[2], "utf8"));
let failed = 0;
for (const { file, doc } of docs) {
  const key = `${doc.apiVersion}/${doc.kind}`;
  const Model = models[key];
  const what = `${file}: ${key} ${doc.metadata?.name}`;
  if (!Model) {
    console.error(`${what}: no schema known for this kind`);
    failed++;
    continue;
  }
  try {
    new Model(doc).validate();
    console.log(`   ${what}: valid`);
  } catch (e) {
    console.error(`${what}: ${e.message}`);
    failed++;
  }
}
if (docs.length === 0) {
  console.error("no custom resources found (expected the KEDA ScaledObject)");
  failed++;
}
process.exit(failed ? 1 : 0);
