# kubectl apply -k deploy/k8s
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: vla-attc
resources:
  - configmap.yaml
  - pvc.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  # Needs the Prometheus Operator CRDs; remove this line on clusters without them.
  - servicemonitor.yaml
images:
  - name: vla-attc
    newName: vla-attc
    newTag: latest
